"""The side-aware lighting rule (the default, ``lighting="side"``) against the paper's literal one.

A light lights a landmark for a camera only where it reaches the side of the landmark's surface that the camera
sees: open surfaces (a ground plane, terrain, a thin panel) are not lit from behind. Expectations are built here
from the geometry (face normals by cross product, signs of dot products), not from the code's tables.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lidia_core import Camera, LandmarkMap, Scene, Spotlight, Sun, best_view, look_at_T_cw, score
from lidia_core.errors import InvalidInput
from lidia_core.information import pair_trace
from lidia_core.ingest import consistency
from lidia_core.planning import plan_on_sphere

CAMERA = Camera(fx=200.0, fy=200.0, cx=200.0, cy=200.0, width=400, height=400)  # 90° field of view


def plane(half: float = 5.0) -> trimesh.Trimesh:
    """A 10 × 10 m one-sided square at z = 0 (two triangles)."""
    v = np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]])
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)


def plane_map(n: int = 2000, seed: int = 0):
    rng = np.random.default_rng(seed)
    points = np.column_stack([rng.uniform(-4.9, 4.9, (n, 2)), np.zeros(n)])
    mesh = plane()
    _, normals = consistency(points, mesh, 1e-6)
    return LandmarkMap(points), Scene.from_trimesh(mesh), normals


def down_from(height: float = 10.0) -> np.ndarray:
    return look_at_T_cw([[0.0, 0.0, height]], [0.0, 0.0, 0.0])


@pytest.mark.parametrize("flip", [False, True])
def test_plane_with_a_sun_from_below_lights_nothing(flip):
    landmarks, scene, normals = plane_map()
    normals = -normals if flip else normals  # no orientation of the mesh is assumed
    sun = Sun((0.0, 0.0, 1.0))  # travels along +z: from below the plane
    side = score(landmarks, scene, CAMERA, down_from(), [sun], normals=normals)
    paper = score(landmarks, scene, CAMERA, down_from(), [sun], normals=normals, lighting="paper")
    assert side.lighting == "side" and paper.lighting == "paper"
    assert side.n_geo[0] == paper.n_geo[0] > 1500
    assert side.n_lidia[0] == 0 and side.lidia[0] == 0.0
    assert paper.n_lidia[0] == paper.n_geo[0] and paper.lidia[0] == paper.fif[0] > 0  # the paper's rule lights all
    # From above, both rules light every visible landmark.
    above = score(landmarks, scene, CAMERA, down_from(), [Sun((0.0, 0.0, -1.0))], normals=normals)
    assert above.n_lidia[0] == above.n_geo[0] and above.lidia[0] == above.fif[0]


def test_plane_sun_from_below_the_graded_model_and_view_selection_agree():
    landmarks, scene, normals = plane_map(400)
    sun = Sun((0.3, 0.0, 1.0))
    r = score(landmarks, scene, CAMERA, down_from(), [sun], normals=normals)
    assert r.graded[0] == 0.0
    view = best_view(landmarks, scene, CAMERA, [0.0, 0.0, 10.0], [sun], n_directions=50, normals=normals)
    assert view.lighting == "side"
    assert np.all(view.lidia == 0.0) and view.best["lidia"].quality == 0.0
    assert view.best["fif"].quality > 0
    paper = best_view(landmarks, scene, CAMERA, [0.0, 0.0, 10.0], [sun], n_directions=50, normals=normals,
                      lighting="paper")  # fmt: skip
    assert paper.best["lidia"].quality == paper.best["fif"].quality > 0


def test_plane_camera_mounted_light_below_the_plane_lights_nothing():
    """A camera-mounted spotlight 20 m ahead of a camera looking down sits 10 m below the plane, aimed back up."""
    landmarks, scene, normals = plane_map(500)
    lamp = Spotlight.from_degrees((0.0, 0.0, 20.0), (0.0, 0.0, -1.0), 80.0, frame="camera")
    side = score(landmarks, scene, CAMERA, down_from(), [lamp], normals=normals)
    paper = score(landmarks, scene, CAMERA, down_from(), [lamp], normals=normals, lighting="paper")
    assert side.n_lidia[0] == 0 and side.lidia[0] == 0.0
    assert paper.n_lidia[0] > 0.5 * paper.n_geo[0]
    # A headlamp (at the optical centre) always reaches the side its camera sees.
    head = Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 180.0, frame="camera")
    r = score(landmarks, scene, CAMERA, down_from(), [head], normals=normals)
    assert r.n_lidia[0] == r.n_geo[0]


def test_plane_sun_from_below_gives_a_zero_cost_plan():
    landmarks, scene, normals = plane_map(300)
    sun = Sun((0.0, 0.0, 1.0))
    args = (landmarks, scene, CAMERA, [sun], [0.0, 0.0, 0.0], 10.0, [0.0, 0.3, 1.0], [0.3, 0.0, 1.0])
    side = plan_on_sphere(*args, iterations=30, normals=normals)
    paper = plan_on_sphere(*args, iterations=30, normals=normals, lighting="paper")
    assert side.found and np.all(side.qualities == 0.0)
    assert paper.found and np.all(paper.qualities > 0.0)


def heightfield(n: int = 41, size: float = 20.0, amplitude: float = 2.0):
    """A ridged terrain z = A·sin(2π x / 10) on a square grid, slopes up to about 51°."""
    g = np.linspace(-size / 2, size / 2, n)
    x, y = np.meshgrid(g, g, indexing="ij")
    z = amplitude * np.sin(2 * np.pi * x / 10.0)
    vertices = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return trimesh.Trimesh(vertices, faces, process=False)


@pytest.mark.parametrize("elevation_deg", [20.0, -8.0])
def test_terrain_under_a_low_sun_lights_the_slopes_that_face_it(elevation_deg):
    mesh = heightfield()
    corners = mesh.vertices[mesh.faces]
    points = corners.mean(axis=1)  # one landmark at each face's centroid
    up = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    up *= np.sign(up[:, 2:3])  # the terrain's upward normals, for the expectation only
    rng = np.random.default_rng(1)
    stored = up * rng.choice([-1.0, 1.0], size=(len(up), 1))  # the map's normals, in no particular orientation
    landmarks, scene = LandmarkMap(points), Scene.from_trimesh(mesh)
    elevation = np.deg2rad(elevation_deg)
    sun = Sun((np.cos(elevation), 0.0, -np.sin(elevation)))  # low (or just set), travelling along +x
    T = look_at_T_cw([[0.0, 0.0, 30.0], [-6.0, 4.0, 25.0]], [0.0, 0.0, 0.0])
    every = Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 180.0, frame="camera")
    geo = score(landmarks, scene, CAMERA, T, [every], include_landmark_ids=True, normals=stored)
    paper = score(landmarks, scene, CAMERA, T, [sun], include_landmark_ids=True, normals=stored, lighting="paper")
    side = score(landmarks, scene, CAMERA, T, [sun], include_landmark_ids=True, normals=stored)
    facing = up @ -sun.direction  # > 0: the slope faces the sun
    for b in range(T.shape[0]):
        seen = geo.lidia_ids[b]
        assert np.all(points[seen, 2] < 30.0)  # the cameras are above the terrain: they see its upper side
        expected = np.intersect1d(paper.lidia_ids[b], np.flatnonzero(facing >= 0))
        assert side.lidia_ids[b].tolist() == expected.tolist()
        assert np.all(facing[side.lidia_ids[b]] >= 0)  # lit slopes face the sun
        assert len(side.lidia_ids[b]) > 300
        # Above the horizon the slopes turned away are shadowed by the terrain itself (their rays pass under the
        # sheet and hit it again): both rules agree. Just below it, their rays leave the terrain underneath and the
        # paper's rule lights them from behind.
        assert np.any(facing[paper.lidia_ids[b]] < 0) == (elevation_deg < 0)
        C = -T[b, :3, :3].T @ T[b, :3, 3]
        literal = pair_trace(points[expected], C, 1.0, "camera").sum()
        assert side.lidia[b] == pytest.approx(literal, rel=1e-12)


@pytest.mark.parametrize("flip", [False, True])
def test_thin_panel_is_lit_on_one_side_seen_from_both(flip):
    """A single-sheet panel in the plane x = 0, the sun from +x: lit from the front, dark from behind."""
    v = np.array([[0.0, -1.0, -1.0], [0.0, 1.0, -1.0], [0.0, 1.0, 1.0], [0.0, -1.0, 1.0]])
    mesh = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    g = np.linspace(-0.8, 0.8, 7)
    points = np.array([[0.0, a, b] for a in g for b in g])
    _, normals = consistency(points, mesh, 1e-6)
    normals = -normals if flip else normals
    landmarks, scene = LandmarkMap(points), Scene.from_trimesh(mesh)
    sun = Sun((-1.0, 0.2, -0.1))  # travels towards −x: comes from the +x side
    T = look_at_T_cw([[4.0, 0.3, 0.2], [-4.0, -0.3, 0.1]], [0.0, 0.0, 0.0])
    side = score(landmarks, scene, CAMERA, T, [sun], normals=normals)
    paper = score(landmarks, scene, CAMERA, T, [sun], normals=normals, lighting="paper")
    assert side.n_geo.tolist() == [len(points)] * 2
    assert side.n_lidia.tolist() == [len(points), 0]  # front lit, back dark
    assert side.lidia[0] == side.fif[0] and side.lidia[1] == 0.0
    assert paper.n_lidia.tolist() == [len(points)] * 2  # the paper lights the back as well
    # The sun from the other side swaps them.
    other = score(landmarks, scene, CAMERA, T, [Sun((1.0, 0.2, -0.1))], normals=normals)
    assert other.n_lidia.tolist() == [0, len(points)]


def test_closed_box_is_unchanged_by_the_side_rule():
    box = trimesh.creation.box(extents=(2.0, 3.0, 1.5))
    points, _ = trimesh.sample.sample_surface_even(box, 800, seed=3)
    _, normals = consistency(points, box, 1e-6)
    landmarks, scene = LandmarkMap(points), Scene.from_trimesh(box)
    rng = np.random.default_rng(4)
    eye = rng.normal(size=(12, 3))
    eye = 6.0 * eye / np.linalg.norm(eye, axis=1, keepdims=True)
    T = look_at_T_cw(eye, [0.0, 0.0, 0.0])
    lights = [Sun((0.3, -0.5, -0.8)), Spotlight.from_degrees((4.0, 1.0, 2.0), (-1.0, -0.2, -0.5), 60.0)]
    for metric in ("trace", "logdet"):
        side = score(landmarks, scene, CAMERA, T, lights, metric=metric, normals=normals, include_landmark_ids=True)
        paper = score(landmarks, scene, CAMERA, T, lights, metric=metric, normals=normals, include_landmark_ids=True,
                      lighting="paper")  # fmt: skip
        assert 0 < side.n_lidia.sum() < side.n_geo.sum()
        assert side.n_lidia.tolist() == paper.n_lidia.tolist()
        assert [ids.tolist() for ids in side.lidia_ids] == [ids.tolist() for ids in paper.lidia_ids]
        assert side.lidia.tolist() == paper.lidia.tolist()


def test_without_normals_the_paper_rule_applies_and_says_so():
    landmarks, scene, _ = plane_map(200)
    r = score(landmarks, scene, CAMERA, down_from(), [Sun((0.0, 0.0, 1.0))])
    assert r.lighting == "paper" and r.n_lidia[0] == r.n_geo[0] > 0


def test_unknown_lighting_is_refused():
    landmarks, scene, normals = plane_map(10)
    with pytest.raises(InvalidInput, match="lighting"):
        score(landmarks, scene, CAMERA, down_from(), [], normals=normals, lighting="sides")
