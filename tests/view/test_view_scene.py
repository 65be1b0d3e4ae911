"""The view's scene and GUI on the server side (a real viser server, no browser): best views, a plan, lights on
their cameras, FIF on demand, the predictor, metric and landmark selectors, the sun switch."""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("viser", reason="the 3D view needs the view extra (pip install -e '.[view]')")

from lidia_core import InvalidInput, MapNotFound, Spotlight, Sun, best_view, score  # noqa: E402
from lidia_core.demo import demo_ring  # noqa: E402
from lidia_core.geometry import camera_centers, invert_pose, quat_wxyz_to_matrix  # noqa: E402
from lidia_service.schemas import T_cw_to_wire  # noqa: E402
from tests.view.maps import demo as cached_demo  # noqa: E402

LIGHTS = [
    {"type": "sun", "direction": [-0.6, -0.3, -0.74]},
    {"type": "spot", "position": [0, 0, 0], "direction": [0, 0, 1], "half_angle_deg": 20, "frame": "camera"},
    {"type": "spot", "position": [6, 0, 6], "direction": [-1, 0, -1], "half_angle_deg": 15},
]
CORE_LIGHTS = [Sun((-0.6, -0.3, -0.74)), Spotlight.from_degrees((0, 0, 0), (0, 0, 1), 20, frame="camera"),
               Spotlight.from_degrees((6, 0, 6), (-1, 0, -1), 15)]  # fmt: skip
PLAN = demo_ring(6, radius=10.0, height=2.0)


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    from lidia_service.engine import Engine
    from lidia_service.settings import Settings

    return Engine(Settings(demo=True, zenoh=False, store=tmp_path_factory.mktemp("store")))


@pytest.fixture(scope="module")
def view(engine):
    from lidia_view.app import View

    poses = [{"T_cw": T_cw_to_wire(T)["T_cw"]} for T in demo_ring(8)]
    plan = [T_cw_to_wire(T)["pose"] for T in PLAN]
    v = View(engine, "demo", poses=poses, lights=LIGHTS, best_view_at=[14.0, 0.0, 4.0], plan=plan, port=0,
             n_directions=200).start()  # fmt: skip
    assert v.wait_settled(60)
    yield v
    v.stop()


def pose_of(handle, origin) -> np.ndarray:
    """The map pose a frustum shows (the viewer draws about ``origin``)."""
    T_wc = np.eye(4)
    T_wc[:3, :3] = quat_wxyz_to_matrix(np.asarray(handle.wxyz))
    T_wc[:3, 3] = np.asarray(handle.position) + origin
    return invert_pose(T_wc)


def test_view_scene_has_every_part_asked_for(view):
    names = set(view.node_names)
    assert {"/map/mesh", "/map/landmarks", "/lights/sun_0", "/lights/spot_2", "/plan/path"} <= names
    assert {f"/poses/{i}" for i in range(8)} <= names and {f"/plan/{k}" for k in range(6)} <= names
    assert {"/best/lidia", "/best/fif", "/best/graded"} <= names
    assert "/poses/0/light_1" in names  # the headlamp rides on the selected camera
    assert not any(n.startswith("/fif/") for n in names)  # FIF only on demand
    assert view.error is None


def test_view_best_views_are_best_view_of_the_core(view):
    demo = cached_demo()
    expected = best_view(demo.landmarks, demo.scene, demo.camera, [14.0, 0.0, 4.0], CORE_LIGHTS, n_directions=200,
                         normals=demo.normals)  # fmt: skip
    for name, choice in expected.best.items():
        np.testing.assert_allclose(pose_of(view.best_frusta[f"/best/{name}"], view.origin), choice.T_cw, atol=1e-6)


def test_view_plan_path_goes_through_the_plan_poses(view):
    for k, T in enumerate(PLAN):
        np.testing.assert_allclose(pose_of(view.plan_frusta[k], view.origin), T, atol=1e-6)
    demo = cached_demo()
    expected = score(demo.landmarks, demo.scene, demo.camera, PLAN, CORE_LIGHTS, normals=demo.normals)
    np.testing.assert_allclose([r.lidia for r in view.shown.plan_response.results], expected.lidia, rtol=1e-9)
    np.testing.assert_allclose(camera_centers(PLAN)[0] - view.origin, view.plan_frusta[0].position, atol=1e-6)


def test_view_mounted_light_follows_the_selection(view):
    view.select(3)
    assert view.wait_settled(30)
    assert "/poses/3/light_1" in view.node_names and "/poses/0/light_1" not in view.node_names
    view.select(0)
    assert view.wait_settled(30)


def test_view_fif_beside_on_demand(view):
    from lidia_view.model import ramp_colors

    view.fif_beside.value = True
    assert view.wait_settled(30)
    fif = np.array([r.fif for r in view.shown.response.results])
    assert {f"/fif/{i}" for i in range(8)} <= set(view.node_names)
    np.testing.assert_array_equal([h.color for h in view.fif_frusta], ramp_colors(fif, *view.shown.scale))
    view.fif_beside.value = False
    assert view.wait_settled(30)
    assert not any(n.startswith("/fif/") for n in view.node_names)


def test_view_predictor_and_metric_selectors(view):
    from lidia_view.model import ramp_colors

    demo = cached_demo()
    view.predictor.value = "fif"
    view.metric.value = "logdet"
    assert view.wait_settled(30)
    expected = score(demo.landmarks, demo.scene, demo.camera, demo_ring(8), CORE_LIGHTS, metric="logdet",
                     normals=demo.normals)  # fmt: skip
    got = np.array([r.fif for r in view.shown.response.results], dtype=float)
    np.testing.assert_allclose(got, expected.fif, rtol=1e-9)
    np.testing.assert_array_equal([h.color for h in view.frusta], ramp_colors(expected.fif, *view.shown.scale))
    assert "fif" in view.legend.content and "logdet" in view.legend.content
    view.predictor.value = "lidia"
    view.metric.value = "trace"
    assert view.wait_settled(30)


def test_view_landmarks_by_graded_weight(view):
    from lidia_view.model import LIT, ramp_colors

    view.landmark_mode.value = "graded weight"
    assert view.wait_settled(30)
    from lidia_view.model import landmark_sets

    demo = cached_demo()
    sets = landmark_sets(demo, demo_ring(8)[0], CORE_LIGHTS)
    lit = sets.classes == LIT
    np.testing.assert_array_equal(np.asarray(view.cloud.colors)[lit], ramp_colors(sets.weights[lit], 0.0, 1.0))
    view.landmark_mode.value = "sets"
    assert view.wait_settled(30)


def test_view_sun_switch_removes_the_sun(view):
    view.sun_on.value = False
    assert view.wait_settled(30)
    assert "/lights/sun_0" not in view.node_names and all(s["type"] != "sun" for s in view.shown.lights)
    demo = cached_demo()
    expected = score(demo.landmarks, demo.scene, demo.camera, demo_ring(8), CORE_LIGHTS[1:])
    np.testing.assert_allclose([r.lidia for r in view.shown.response.results], expected.lidia, rtol=1e-9)
    view.sun_on.value = True
    assert view.wait_settled(30)
    assert "/lights/sun_0" in view.node_names


def test_view_default_poses_ring_the_map_and_look_at_it(engine):
    from lidia_view.app import View

    v = View(engine, "demo", port=0)
    centres = camera_centers(v.T_cw)
    lo, hi = cached_demo().landmarks.points.min(0), cached_demo().landmarks.points.max(0)
    mid = (lo + hi) / 2
    assert len(v.T_cw) == 24
    np.testing.assert_allclose(np.linalg.norm((centres - mid)[:, :2], axis=1), 1.2 * np.linalg.norm(hi - lo))
    axes = v.T_cw[:, 2, :3]  # optical axes in the world
    towards = (mid - centres) / np.linalg.norm(mid - centres, axis=1)[:, None]
    np.testing.assert_allclose(np.einsum("ij,ij->i", axes, towards), 1.0, atol=1e-9)


def test_view_unknown_map_or_no_poses_is_refused(engine):
    from lidia_view.app import View

    with pytest.raises(MapNotFound):
        View(engine, "nosuchmap", port=0)
    with pytest.raises(InvalidInput, match="poses"):
        View(engine, "demo", poses=[], port=0)
    with pytest.raises(InvalidInput, match="plan"):
        View(engine, "demo", plan=[{"T_cw": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}], port=0)


def test_view_gui_changes_return_at_once_and_the_latest_wins(view):
    from lidia_view.model import sun_direction

    assert view.wait_settled(30)
    before = view.n_updates
    slowest = 0.0
    for az in range(-100, -60, 4):  # ten slider moves in a row, as a drag sends them
        t0 = time.perf_counter()
        view.azimuth.value = float(az)
        slowest = max(slowest, time.perf_counter() - t0)
    assert slowest < 0.05  # no scoring on the caller's thread
    assert view.wait_settled(30)
    assert 1 <= view.n_updates - before < 10
    sun = next(s for s in view.shown.lights if s["type"] == "sun")
    np.testing.assert_allclose(sun["direction"], sun_direction(-64.0, view.elevation.value), atol=1e-12)


def test_view_of_a_map_without_mesh_shows_landmarks_and_no_graded(engine, tmp_path):
    from lidia_core import LandmarkMap
    from lidia_core.store import MapBundle
    from lidia_view.app import View

    demo = cached_demo()
    engine.store.save("bare", MapBundle(LandmarkMap(demo.landmarks.points), demo.camera, None, None, {}))
    v = View(engine, "bare", poses=[{"T_cw": T_cw_to_wire(T)["T_cw"]} for T in demo_ring(4)], lights=LIGHTS,
             port=0).start()  # fmt: skip
    try:
        assert v.wait_settled(30) and v.error is None
        assert "/map/mesh" not in v.node_names and "/map/landmarks" in v.node_names
        assert not v.has_graded and "graded" not in v.predictor.options
        expected = score(LandmarkMap(demo.landmarks.points), None, demo.camera, demo_ring(4), CORE_LIGHTS)
        np.testing.assert_allclose([r.lidia for r in v.shown.response.results], expected.lidia, rtol=1e-9)
        assert v.shown.counts["hidden"] == 0  # nothing occludes without a mesh
    finally:
        v.stop()


def test_view_of_a_map_far_from_its_origin_is_drawn_about_its_centre(engine):
    """5,000 km out, float32 (what viser draws in) has half-metre steps: the view draws about the map's centre."""
    from lidia_core import LandmarkMap
    from lidia_core.store import MapBundle
    from lidia_view.app import View

    demo = cached_demo()
    shift = np.array([5.0e6, -2.0e6, 100.0])
    engine.store.save("far", MapBundle(LandmarkMap(demo.landmarks.points + shift), demo.camera, None, None, {}))
    T = demo_ring(4).copy()
    T[:, :3, 3] -= np.einsum("bij,j->bi", T[:, :3, :3], shift)  # the same cameras, moved with the map
    v = View(engine, "far", poses=[{"T_cw": T_cw_to_wire(t)["T_cw"]} for t in T], port=0).start()
    try:
        assert v.wait_settled(30) and v.error is None
        lo, hi = demo.landmarks.points.min(0), demo.landmarks.points.max(0)
        np.testing.assert_allclose(v.origin, (lo + hi) / 2 + shift)
        np.testing.assert_allclose(np.asarray(v.cloud.points), demo.landmarks.points - (lo + hi) / 2, atol=1e-5)
        for k, h in enumerate(v.frusta):
            np.testing.assert_allclose(pose_of(h, v.origin)[:3, :3], T[k, :3, :3], atol=1e-6)
            np.testing.assert_allclose(np.asarray(h.position), camera_centers(T)[k] - v.origin, atol=1e-5)
    finally:
        v.stop()


def test_view_sun_back_where_it_was_reuses_the_engines_cached_masks(view, engine):
    def count(event: str) -> float:
        return engine.registry.get_sample_value("lidia_cache_events_total", {"kind": "mask", "event": event}) or 0.0

    view.azimuth.value = 11.0
    assert view.wait_settled(30)
    view.azimuth.value = 12.0
    assert view.wait_settled(30)
    misses, hits = count("miss"), count("hit")
    view.azimuth.value = 11.0  # a sun the engine has seen: its mask comes from the cache
    assert view.wait_settled(30)
    assert count("miss") == misses and count("hit") > hits
