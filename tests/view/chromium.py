"""A headless Chromium driven over the DevTools protocol (a websocket), for the tests of the 3D view.

It records the websocket frames the page receives (viser's client runs its socket in a worker, which is attached
to as it starts), takes screenshots, and stops with its process. Debian's ``chromium`` package; no other driver.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request

FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--remote-debugging-port=0",
         # WebGL in software (SwiftShader) without a GPU: allowed today under --disable-gpu, asked for explicitly
         # since Chromium phases out the silent fallback
         "--enable-unsafe-swiftshader",
         # nothing but loopback: the view must work with no internet
         "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1")  # fmt: skip


def chromium_binary() -> str | None:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    return None


class Chromium:
    def __init__(self, width: int = 1100, height: int = 700, timeout: float = 20.0):
        from websockets.sync.client import connect

        binary = chromium_binary()
        if binary is None:
            raise RuntimeError("no chromium binary on PATH")
        self.profile = tempfile.mkdtemp(prefix="lidia-chromium-")
        self.proc = subprocess.Popen(
            [binary, *FLAGS, f"--user-data-dir={self.profile}", f"--window-size={width},{height}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        port_file = os.path.join(self.profile, "DevToolsActivePort")
        deadline = time.monotonic() + timeout
        while True:
            try:
                with open(port_file) as fh:
                    lines = fh.read().split()
                if len(lines) >= 2:
                    break
            except FileNotFoundError:
                pass
            if time.monotonic() > deadline or self.proc.poll() is not None:
                self.close()
                raise RuntimeError("chromium did not start its DevTools endpoint")
            time.sleep(0.05)
        targets = json.load(urllib.request.urlopen(f"http://127.0.0.1:{lines[0]}/json/list", timeout=timeout))
        page = next(t for t in targets if t["type"] == "page")
        self.ws = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=timeout)
        self._id = 0
        self._events: list[dict] = []
        self.frames: list[bytes] = []  # binary websocket frames the page (or its workers) received
        self.requests: list[str] = []  # every URL the page (or its workers) asked for
        self.call("Page.enable")
        self.call("Network.enable")
        self.call("Target.setAutoAttach", autoAttach=True, waitForDebuggerOnStart=True, flatten=True)

    def call(self, method: str, session: str | None = None, timeout: float = 20.0, **params) -> dict:
        self._id += 1
        message = {"id": self._id, "method": method, "params": params}
        if session:
            message["sessionId"] = session
        self.ws.send(json.dumps(message))
        deadline = time.monotonic() + timeout
        while True:
            reply = json.loads(self.ws.recv(timeout=max(deadline - time.monotonic(), 0.01)))
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self._events.append(reply)

    def pump(self, seconds: float = 0.05) -> None:
        """Read the events that arrive within ``seconds``; attach to new workers, keep websocket frames."""
        deadline = time.monotonic() + seconds
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                self._events.append(json.loads(self.ws.recv(timeout=left)))
            except TimeoutError:
                break
        while self._events:
            event = self._events.pop(0)
            method = event.get("method")
            if method == "Target.attachedToTarget":
                session = event["params"]["sessionId"]
                self.call("Network.enable", session=session)
                self.call("Runtime.runIfWaitingForDebugger", session=session)
            elif method == "Network.requestWillBeSent":
                self.requests.append(event["params"]["request"]["url"])
            elif method == "Network.webSocketCreated":
                self.requests.append(event["params"]["url"])
            elif method == "Network.webSocketFrameReceived":
                response = event["params"]["response"]
                if response.get("opcode") == 2:
                    self.frames.append(base64.b64decode(response["payloadData"]))

    def navigate(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True).get("result", {}).get("value")

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        ws = getattr(self, "ws", None)
        if ws is not None:
            ws.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        shutil.rmtree(self.profile, ignore_errors=True)


def viser_messages(frame: bytes) -> list[dict]:
    """The messages of one viser websocket frame: 8 + 8 bytes of sizes, zstd-compressed msgpack, binary buffers."""
    import msgspec
    import zstandard

    size, compressed = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + compressed], max_output_size=size)
    return list(msgspec.msgpack.decode(inner)["messages"])
