"""The 3D view in a real headless Chromium: the demo map with a sun and the 24 ring poses.

The page must connect (viser's server lists it as a client only after its first camera message), receive exactly
the scene nodes asked for (decoded from the websocket frames the browser got), and draw something that is not
blank where the mesh is. Moving the sun slider through its server-side handle re-scores the poses.

``LIDIA_VIEW_SCREENSHOT=docs/view_demo.png`` writes the screenshot the README shows.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("viser", reason="the 3D view needs the view extra (pip install -e '.[view]')")

from lidia_core import Sun, score  # noqa: E402
from lidia_core.demo import demo_ring  # noqa: E402
from lidia_core.geometry import quat_wxyz_to_matrix  # noqa: E402
from lidia_service.schemas import T_cw_to_wire  # noqa: E402
from tests.view.chromium import Chromium, chromium_binary, viser_messages  # noqa: E402
from tests.view.maps import demo as cached_demo  # noqa: E402

if chromium_binary() is None:
    pytest.skip("no chromium on PATH (Debian: apt-get install chromium; .ci/run installs it)", allow_module_level=True)

SUN = [-0.6, -0.3, -0.74]
ROOTS = ("/map", "/lights", "/poses", "/best", "/plan", "/fif")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    from lidia_service.engine import Engine
    from lidia_service.settings import Settings
    from lidia_view.app import View

    engine = Engine(Settings(demo=True, zenoh=False, store=tmp_path_factory.mktemp("store")))
    poses = [{"T_cw": T_cw_to_wire(T)["T_cw"]} for T in demo_ring()]
    view = View(engine, "demo", poses=poses, lights=[{"type": "sun", "direction": SUN}], port=0).start()
    assert view.wait_settled(30), "the first scoring did not finish"
    browser = Chromium(width=1100, height=700)
    try:
        browser.navigate(view.url)
        deadline = time.monotonic() + 20
        while not view.server.get_clients():
            assert time.monotonic() < deadline, "the page never connected"
            browser.pump(0.05)
        browser.pump(1.0)  # the replay of the scene, and a few frames drawn
        # close the client's notice that WebGL runs in software (headless, no GPU), then let it redraw
        browser.evaluate("document.querySelectorAll('.mantine-Notification-root button').forEach(b => b.click())")
        browser.pump(0.5)
        shot = browser.screenshot()
        deadline = time.monotonic() + 8  # a loaded machine may draw late: wait for the mesh, a bounded time
        while len(mesh_colours(view, shot)) < MIN_COLOURS and time.monotonic() < deadline:
            browser.pump(0.3)
            shot = browser.screenshot()
        yield {"view": view, "browser": browser, "shot": shot}
    finally:
        browser.close()
        view.stop()


MIN_COLOURS = 50


def mesh_colours(view, shot: bytes) -> np.ndarray:
    """The distinct colours of the screenshot inside the mesh's box, (K, 3) uint8."""
    import cv2

    image = cv2.imdecode(np.frombuffer(shot, np.uint8), cv2.IMREAD_COLOR)
    height, width = image.shape[:2]
    camera = next(iter(view.server.get_clients().values())).camera
    x0, x1, y0, y1 = mesh_box(camera, view.stored.scene.vertices - view.origin, width, height)
    assert x1 - x0 > 40 and y1 - y0 > 40, "the mesh is not in the picture"
    return np.unique(image[y0:y1, x0:x1].reshape(-1, 3), axis=0)


def received_nodes(frames) -> set[str]:
    """Names of the scene nodes created by the messages the browser received (our roots only)."""
    names = set()
    for frame in frames:
        for message in viser_messages(frame):
            name = message.get("name")
            if name and name.startswith(ROOTS) and not message["type"].startswith(("Set", "Remove")):
                names.add(name)
    return names


def test_view_page_connects_as_a_viser_client(session):
    clients = session["view"].server.get_clients()
    assert len(clients) == 1
    camera = next(iter(clients.values())).camera
    assert camera.image_width > 0 and camera.image_height > 0  # it reported its canvas


def test_view_page_asks_for_nothing_beyond_the_view_server(session):
    port = session["view"].port
    urls = session["browser"].requests
    assert any(u.startswith(f"ws://127.0.0.1:{port}") for u in urls), urls
    outside = [u for u in urls if not u.startswith((f"http://127.0.0.1:{port}/", f"ws://127.0.0.1:{port}", "data:",
                                                     "blob:"))]  # fmt: skip
    assert outside == []


def test_view_browser_received_the_requested_scene_nodes(session):
    expected = {"/map", "/map/mesh", "/map/landmarks", "/lights", "/lights/sun_0", "/poses"}
    expected |= {f"/poses/{i}" for i in range(24)}
    got = received_nodes(session["browser"].frames)
    assert got == expected
    assert set(session["view"].node_names) | {"/map", "/lights", "/poses"} == expected


def mesh_box(camera, vertices: np.ndarray, width: int, height: int) -> tuple[int, int, int, int]:
    """The pixel box of the mesh in the screenshot, from the camera the client reported (OpenCV convention)."""
    R_wc = quat_wxyz_to_matrix(np.asarray(camera.wxyz))
    p = (vertices - np.asarray(camera.position)) @ R_wc  # camera frame
    f = (camera.image_height / 2) / np.tan(camera.fov / 2)
    u = f * p[:, 0] / p[:, 2] + camera.image_width / 2
    v = f * p[:, 1] / p[:, 2] + camera.image_height / 2
    sx, sy = width / camera.image_width, height / camera.image_height
    x0, x1 = int(max(u.min() * sx, 0)), int(min(u.max() * sx, width))
    y0, y1 = int(max(v.min() * sy, 0)), int(min(v.max() * sy, height))
    return x0, x1, y0, y1


def test_view_screenshot_is_not_blank_where_the_mesh_is(session):
    import cv2

    colours = mesh_colours(session["view"], session["shot"])
    assert len(colours) >= MIN_COLOURS, f"only {len(colours)} distinct colours where the mesh is"
    image = cv2.imdecode(np.frombuffer(session["shot"], np.uint8), cv2.IMREAD_COLOR)
    camera = next(iter(session["view"].server.get_clients().values())).camera
    x0, x1, y0, y1 = mesh_box(camera, cached_demo().scene.vertices - session["view"].origin, image.shape[1],
                              image.shape[0])  # fmt: skip
    region = image[y0:y1, x0:x1].reshape(-1, 3)
    background = np.all(region >= 250, axis=1).mean()
    assert background < 0.95, f"{background:.0%} of the mesh's box is background"  # a blank page: 100%
    out = os.environ.get("LIDIA_VIEW_SCREENSHOT")
    if out:
        Path(out).write_bytes(session["shot"])


def shown_numbers(markdown: str) -> dict:
    return {k: (None if v == "−∞" else float(v)) for k, v in re.findall(r"\| (\w+) \| ([^|]+?) \|", markdown)}


def test_view_sun_slider_rescores_the_poses(session):
    from lidia_view.model import quality_scale, ramp_colors

    view, browser = session["view"], session["browser"]
    before = [tuple(h.color) for h in view.frusta]
    n_frames = len(browser.frames)
    az, el = -150.0, 35.0
    view.azimuth.value = az  # the server-side GUI handles, as a user's drag would set them
    view.elevation.value = el
    assert view.wait_settled(30)
    after = [tuple(h.color) for h in view.frusta]
    assert sum(a != b for a, b in zip(before, after)) >= 6

    a, e = np.deg2rad(az), np.deg2rad(el)
    sun = Sun(-np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)]))
    demo = cached_demo()
    expected = score(demo.landmarks, demo.scene, demo.camera, demo_ring(), [sun], normals=demo.normals)
    scale = quality_scale(expected.lidia, expected.fif, expected.graded)
    np.testing.assert_array_equal(np.array(after), ramp_colors(expected.lidia, *scale))
    numbers = shown_numbers(view.numbers.content)
    i = int(view.pose.value)
    for key in ("lidia", "fif", "graded"):
        np.testing.assert_allclose(numbers[key], getattr(expected, key)[i], rtol=1e-5)
    for key in ("n_fov", "n_geo", "n_lidia"):
        assert numbers[key] == getattr(expected, key)[i]

    browser.pump(0.5)  # the new colours reached the browser too
    updated = [m for f in browser.frames[n_frames:] for m in viser_messages(f)]
    assert any(str(m.get("name", "")).startswith("/poses/") for m in updated)


def test_view_selecting_a_pose_shows_its_numbers(session):
    view = session["view"]
    view.select(7)
    assert view.wait_settled(30)
    numbers = shown_numbers(view.numbers.content)
    r = view.shown.response.results[7]
    assert numbers["lidia"] == pytest.approx(r.lidia, rel=1e-5) and numbers["n_geo"] == r.n_geo
    assert view.shown.counts["visible, lit"] == r.n_lidia
    assert view.frusta[7].scale > view.frusta[0].scale


def test_view_click_on_a_frustum_selects_it(session):
    """A real mouse click in the page, on the far edge of the frustum nearest the browser's camera."""
    from lidia_core.geometry import invert_pose

    view, browser = session["view"], session["browser"]
    camera = next(iter(view.server.get_clients().values())).camera
    R_wc = quat_wxyz_to_matrix(np.asarray(camera.wxyz))
    f = (camera.image_height / 2) / np.tan(camera.fov / 2)
    # viser draws the far rectangle at (±x, ±y, z) scaled to a fixed volume; its top edge's midpoint is (0, -y, z)
    y, x = np.tan(view._fov / 2), np.tan(view._fov / 2) * view._aspect
    volume = np.cbrt(x * y / 3)
    candidates = []
    for k, handle in enumerate(view.frusta):
        T_wc = invert_pose(view.T_cw[k])
        point = T_wc[:3, :3] @ (np.array([0.0, -y, 1.0]) / volume * handle.scale) + T_wc[:3, 3]
        p = (point - view.origin - np.asarray(camera.position)) @ R_wc
        u, v = f * p[0] / p[2] + camera.image_width / 2, f * p[1] / p[2] + camera.image_height / 2
        if 40 < u < 0.6 * camera.image_width and 40 < v < camera.image_height - 40 and k != view.pose.value:
            candidates.append((p[2], k, u, v))
    assert candidates, "no frustum to click in the picture"
    _, k, u, v = min(candidates)
    for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
        browser.call("Input.dispatchMouseEvent", type=kind, x=float(u), y=float(v), clickCount=1,
                     button="none" if kind == "mouseMoved" else "left")  # fmt: skip
        browser.pump(0.1)
    deadline = time.monotonic() + 10
    while view.pose.value != k and time.monotonic() < deadline:
        browser.pump(0.1)
    assert view.pose.value == k
    assert view.wait_settled(30)
    numbers = shown_numbers(view.numbers.content)
    assert numbers["n_lidia"] == view.shown.response.results[k].n_lidia
    assert view.numbers.content.startswith(f"**pose {k}**")
