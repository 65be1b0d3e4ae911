"""The zenoh side is private to the machine by default, like REST on 127.0.0.1: a session built from the
settings alone listens on loopback only, scouts no multicast, and caps the size of a message."""

from __future__ import annotations

import json
import os
from pathlib import Path

from lidia_service.settings import Settings
from lidia_service.zenoh_api import zenoh_config


def _listening_addresses() -> set[str]:
    """Local addresses of this process's listening TCP sockets, from /proc (IPv4 and IPv6, hex as the kernel
    writes them: 0100007F is 127.0.0.1)."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = set()
    for table in ("/proc/self/net/tcp", "/proc/self/net/tcp6"):
        if not Path(table).exists():
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] == "0A" and fields[9] in inodes:  # LISTEN
                found.add(fields[1].split(":")[0])
    return found


LOOPBACK = {"0100007F", "00000000000000000000000001000000"}  # 127.0.0.1, ::1


def test_a_default_session_listens_on_loopback_only(tmp_path):
    import zenoh

    settings = Settings(store=tmp_path, instance="lidia_defaults")
    config = zenoh_config(settings)
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("transport/link/rx/max_message_size")) > settings.max_body_bytes
    before = _listening_addresses()
    session = zenoh.open(config)
    try:
        opened = _listening_addresses() - before
        assert opened and opened <= LOOPBACK, opened
    finally:
        session.close()


def test_explicit_endpoints_or_a_config_file_decide(tmp_path):
    wide = zenoh_config(Settings(store=tmp_path, instance="w", zenoh_listen=["tcp/0.0.0.0:7447"]))
    assert json.loads(wide.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    (tmp_path / "z.json5").write_text(json.dumps({"mode": "peer", "listen": {"endpoints": ["tcp/0.0.0.0:0"]}}))
    from_file = zenoh_config(Settings(store=tmp_path, instance="f", zenoh_config=tmp_path / "z.json5"))
    assert json.loads(from_file.get_json("listen/endpoints")) == ["tcp/0.0.0.0:0"]
    router = zenoh_config(Settings(store=tmp_path, instance="r", zenoh_mode="router"))
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
