"""The fast visibility mode (lidia_core.culling and its kernels) against the exact mode and analytic scenes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import spearmanr

from lidia_core import InvalidInput, LandmarkMap, Scene, Sun, best_view, culling, look_at_T_cw, score
from lidia_core.city import city_camera, generate_city, street_poses
from lidia_core.demo import demo_scene
from lidia_core.fov import fov_mask
from lidia_core.kernels import MIN_SQ_DISTANCE
from lidia_core.planning import plan_in_box

SUN = Sun((-0.5, -0.3, -0.8))


@pytest.fixture(scope="module")
def city():
    """A small generated city with enough landmarks for the fast mode to apply."""
    return generate_city(300.0, 80_000, seed=4)


@pytest.fixture(scope="module")
def city_runs(city):
    """Both modes on the same 60 street-level poses under one sun."""
    T = street_poses(city, 60, seed=2)
    camera = city_camera()
    runs = {mode: score(city.landmarks, city.scene, camera, T, [SUN], include_landmark_ids=True, visibility=mode)
            for mode in ("exact", "fast")}  # fmt: skip
    return T, runs


def test_tree_boxes_hold_their_landmarks_and_their_children():
    points = np.random.default_rng(0).normal(size=(1000, 3))
    tree = culling.build_tree(points, leaf_size=16)
    n_leaves = 1 << (tree.n_levels - 1)
    assert tree.lo.shape == (2 * n_leaves - 1, 3) and n_leaves * 16 >= 1000 > (n_leaves // 2) * 16
    for j in range(n_leaves):
        node = n_leaves - 1 + j
        held = points[j * 16 : (j + 1) * 16]
        if held.size:
            assert np.all(tree.lo[node] <= held) and np.all(held <= tree.hi[node])
            np.testing.assert_array_equal(tree.lo[node], held.min(axis=0))
        else:
            assert np.all(tree.lo[node] > tree.hi[node])  # empty
    for node in range(n_leaves - 1):
        for child in (2 * node + 1, 2 * node + 2):
            if tree.lo[child, 0] <= tree.hi[child, 0]:
                assert np.all(tree.lo[node] <= tree.lo[child]) and np.all(tree.hi[child] <= tree.hi[node])


def test_depth_grid_of_a_plane_seen_square_on_is_its_distance():
    plane = Scene(np.array([[-50.0, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]]), np.array([[0, 1, 2], [0, 2, 3]]))
    T = look_at_T_cw([[0.3, -0.2, 10.0]], [0.3, -0.2, 0.0])
    grids = culling.depth_grids(plane, T, city_camera())
    assert grids.depth.shape == (1, *culling.depth_grid_shape(city_camera()))
    np.testing.assert_allclose(grids.depth, 10.0, rtol=1e-5)  # z-depth, not the distance along the ray
    assert np.all(grids.texel_ref == -1) and grids.fine.shape[0] == 0  # a plane does not bend anywhere


def test_depth_grid_refines_the_texels_at_an_edge_and_misses_read_far():
    # The plane's edge at x = 0 runs through the image: beyond it the rays hit nothing.
    plane = Scene(np.array([[-50.0, -50, 0], [0, -50, 0], [0, 50, 0], [-50, 50, 0]]), np.array([[0, 1, 2], [0, 2, 3]]))
    T = look_at_T_cw([[0.0, 0.0, 10.0]], [0.0, 0.0, 0.0])
    grids = culling.depth_grids(plane, T, city_camera())
    assert np.any(grids.depth > 1e30) and np.any(np.abs(grids.depth - 10.0) < 1e-3)
    refined = grids.texel_ref[0] >= 0
    assert refined.any() and refined.sum() < refined.size // 4  # only along the edge
    # The finer grids' corners are the depth grid's, and neighbouring texels share their edges' points: cast once.
    assert grids.depth.size < grids.n_rays < grids.depth.size + grids.fine.size - 4 * grids.fine.shape[0]
    # Their values are the plane's (z-depth 10 m) or a miss, by the side of the edge each ray passes.
    assert np.all((np.abs(grids.fine - 10.0) < 1e-3) | (grids.fine > 1e30))
    assert np.any(np.abs(grids.fine - 10.0) < 1e-3) and np.any(grids.fine > 1e30)


def test_fov_counts_equal_the_exact_count(city):
    T = street_poses(city, 12, seed=5)
    T = np.concatenate([T, look_at_T_cw([[0.0, 0.0, 300.0], [10.0, 20.0, 40.0]], [0.0, 0.0, 0.0])])
    ordered = city.landmarks.spatially_ordered
    mask = fov_mask(ordered.points, T, city_camera())
    centers = -np.einsum("bji,bj->bi", T[:, :3, :3], T[:, :3, 3])
    far = ((ordered.points[None] - centers[:, None]) ** 2).sum(-1) >= MIN_SQ_DISTANCE
    np.testing.assert_array_equal(culling.fov_counts(ordered, T, city_camera()), (mask & far).sum(axis=1))


def test_fast_mode_sees_a_subset_of_the_exact_sets(city_runs):
    _, runs = city_runs
    exact, fast = runs["exact"], runs["fast"]
    assert np.all(fast.n_geo <= exact.n_geo) and np.all(fast.n_lidia <= exact.n_lidia)
    for ids_fast, ids_exact in zip(fast.lidia_ids, exact.lidia_ids):
        assert np.isin(ids_fast, ids_exact).all()
    assert np.all(fast.lidia <= exact.lidia * (1 + 1e-12))  # the trace sums fewer positive terms


def test_fast_mode_agrees_with_exact_within_the_bounds_and_casts_fewer_rays(city_runs):
    _, runs = city_runs
    exact, fast = runs["exact"], runs["fast"]
    assert np.mean(np.abs(fast.n_geo - exact.n_geo) / np.maximum(1, exact.n_geo)) <= 0.01
    assert np.mean(np.abs(fast.n_lidia - exact.n_lidia) / np.maximum(1, exact.n_lidia)) <= 0.01
    assert spearmanr(fast.lidia, exact.lidia).statistic >= 0.995
    assert fast.n_rays < 0.7 * exact.n_rays  # it culled (and did not fall back to the exact rays)


def test_fast_mode_is_exact_where_the_culling_is_right(city_runs):
    # Poses whose P_geo is the same in both modes have the same quality bit for bit (same rays, same order).
    _, runs = city_runs
    exact, fast = runs["exact"], runs["fast"]
    same = fast.n_geo == exact.n_geo
    assert same.mean() > 0.5
    np.testing.assert_array_equal(fast.lidia[same], exact.lidia[same])
    np.testing.assert_array_equal(fast.fif[same], exact.fif[same])


def test_fast_mode_without_a_mesh_is_the_exact_mode(city):
    T = street_poses(city, 20, seed=6)
    kw = {"metric": "logdet", "include_landmark_ids": True}
    exact = score(city.landmarks, None, city_camera(), T, [SUN], **kw)
    fast = score(city.landmarks, None, city_camera(), T, [SUN], visibility="fast", **kw)
    for key in ("lidia", "fif", "n_fov", "n_geo", "n_lidia"):
        np.testing.assert_array_equal(getattr(fast, key), getattr(exact, key))
    assert all(np.array_equal(a, b) for a, b in zip(fast.lidia_ids, exact.lidia_ids))


def test_fast_mode_on_the_demo_is_the_exact_mode():
    demo = demo_scene()
    T = look_at_T_cw([[14.0, 1.0, 2.0], [-3.0, 12.0, -4.0]], [0.0, 0.0, 0.0])
    exact = score(demo.landmarks, demo.scene, demo.camera, T, [SUN])
    fast = score(demo.landmarks, demo.scene, demo.camera, T, [SUN], visibility="fast")
    np.testing.assert_array_equal(fast.lidia, exact.lidia)
    assert fast.n_rays == exact.n_rays


def test_fast_mode_falls_back_where_everything_is_in_view():
    # A closed box studded with landmarks, seen from around: the grid rules little out, the rest is exact.
    rng = np.random.default_rng(1)
    import trimesh

    mesh = trimesh.creation.box(extents=(4.0, 3.0, 2.0))
    points, _ = trimesh.sample.sample_surface(mesh, 30_000, seed=2)
    landmarks, scene = LandmarkMap(np.asarray(points)), Scene(mesh.vertices, mesh.faces)
    d = rng.normal(size=(40, 3))
    T = look_at_T_cw(12.0 * d / np.linalg.norm(d, axis=1, keepdims=True), [0.0, 0.0, 0.0])
    exact = score(landmarks, scene, city_camera(), T, [SUN])
    fast = score(landmarks, scene, city_camera(), T, [SUN], visibility="fast")
    np.testing.assert_array_equal(fast.n_geo, exact.n_geo)
    np.testing.assert_array_equal(fast.lidia[culling_probe():], exact.lidia[culling_probe():])


def culling_probe() -> int:
    return culling.PROBE_POSES


def test_best_view_fast_matches_exact_in_the_city(city):
    position = -street_poses(city, 1, seed=8)[0, :3, :3].T @ street_poses(city, 1, seed=8)[0, :3, 3]
    views = {mode: best_view(city.landmarks, city.scene, city_camera(), position, [SUN], n_directions=300,
                             visibility=mode) for mode in ("exact", "fast")}  # fmt: skip
    exact, fast = views["exact"], views["fast"]
    assert fast.n_rays < exact.n_rays
    assert np.all(fast.fif <= exact.fif * (1 + 1e-9))  # a subset of the landmarks, positive terms
    for name in ("lidia", "fif"):
        k = exact.best[name].index
        assert getattr(fast, name).ravel()[k] >= (1 - 0.03) * getattr(exact, name).ravel()[k]
        # The quality reported for the fast winner is score() of its pose in the fast mode.
        again = score(city.landmarks, city.scene, city_camera(), fast.best[name].T_cw, [SUN], visibility="fast")
        assert getattr(again, name)[0] == fast.best[name].quality


def test_plan_in_the_city_takes_the_fast_mode(city):
    from lidia_core.city import BLOCK_M, STREET_M

    line, seg = (int(v[0]) for v in np.nonzero(city.open_segments[0]))  # an open street along x
    y, x0 = city.streets[line], city.streets[seg] + STREET_M / 2
    lo, hi = np.array([x0, y - 3.0, 1.0]), np.array([x0 + BLOCK_M, y + 3.0, 3.0])
    plans = {mode: plan_in_box(city.landmarks, city.scene, city_camera(), [SUN], lo, hi, lo + 0.5, hi - 0.5,
                               target=np.array([x0 + BLOCK_M + 80.0, y, 1.6]), iterations=80, step=10.0,
                               visibility=mode) for mode in ("exact", "fast")}  # fmt: skip
    assert plans["exact"].found and plans["fast"].found
    np.testing.assert_allclose(plans["fast"].length, plans["exact"].length, rtol=0.05)


def test_unknown_visibility_is_refused(city):
    T = street_poses(city, 1)
    with pytest.raises(InvalidInput, match="visibility"):
        score(city.landmarks, city.scene, city_camera(), T, [SUN], visibility="quick")
    with pytest.raises(InvalidInput, match="visibility"):
        best_view(city.landmarks, city.scene, city_camera(), [0.0, 0.0, 1.6], visibility="quick")


def test_fast_mode_with_camera_mounted_lights_and_the_graded_model(city):
    # A spotlight beside the optical centre (its own rays, the NumPy path) and a headlamp, with normals.
    from lidia_core import Spotlight

    T = street_poses(city, 30, seed=2)
    lights = [SUN, Spotlight.from_degrees((0.3, 0.0, 0.0), (0.0, 0.0, 1.0), 30.0, frame="camera"),
              Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 20.0, frame="camera")]  # fmt: skip
    exact = score(city.landmarks, city.scene, city_camera(), T, lights, normals=city.normals)
    fast = score(city.landmarks, city.scene, city_camera(), T, lights, normals=city.normals, visibility="fast")
    same = fast.n_geo == exact.n_geo
    assert same.mean() > 0.5 and fast.n_rays < exact.n_rays
    for key in ("lidia", "fif", "graded", "n_lidia"):
        np.testing.assert_array_equal(getattr(fast, key)[same], getattr(exact, key)[same])
    assert np.all(fast.n_lidia <= exact.n_lidia)


def test_readme_fast_mode_snippet_runs_and_prints_both_modes(capsys):
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    section = readme.split('## Large open maps: `visibility="fast"`', 1)[1]
    block = section.split("```python\n", 1)[1].split("```", 1)[0]
    exec(compile(block, "README.md", "exec"), {})
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in lines] == ["exact", "fast"]
    rays = [float(line.split(": ")[1].split(" rays")[0].replace(",", "")) for line in lines]
    assert rays[1] < rays[0]
