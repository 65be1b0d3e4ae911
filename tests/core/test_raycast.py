"""Segment occlusion on Embree: walls, holes, degenerate faces, far-away scenes, threading."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lidia_core import InvalidInput, Scene
from lidia_core.raycast import _PARALLEL_MIN_RAYS


def test_raycast_segment_through_wall_is_occluded(wall_scene):
    starts = np.array([[-5.0, 0.0, 0.0], [-5.0, 0.0, 0.0], [-5.0, 0.0, 0.0]])
    ends = np.array([[5.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [5.0, 0.0, 5.0]])  # through, short of it, over it
    assert wall_scene.occluded_segments(starts, ends).tolist() == [True, False, False]


def test_raycast_segment_is_symmetric(wall_scene):
    rng = np.random.default_rng(1)
    a = rng.uniform(-4, 4, size=(500, 3))
    b = rng.uniform(-4, 4, size=(500, 3))
    np.testing.assert_array_equal(wall_scene.occluded_segments(a, b), wall_scene.occluded_segments(b, a))


def test_raycast_landmark_on_surface_does_not_occlude_itself(wall_scene):
    on_front = np.array([[-0.05, 0.3, -0.2]])  # on the wall's -x face
    assert not wall_scene.occluded_segments(on_front, [[-5.0, 0.0, 0.0]])[0]
    assert wall_scene.occluded_segments(on_front, [[5.0, 0.0, 0.0]])[0]


def test_raycast_segment_ends_exactly_before_far_surface(wall_scene):
    # The segment stops 1 mm short of the wall: free. It ends 1 mm inside the wall's material: blocked.
    assert not wall_scene.occluded_segments([[-5.0, 0.0, 0.0]], [[-0.051, 0.0, 0.0]])[0]
    assert wall_scene.occluded_segments([[-5.0, 0.0, 0.0]], [[-0.049, 0.0, 0.0]])[0]


def _square_with_hole() -> trimesh.Trimesh:
    """A 4 × 4 m square frame in the plane z = 0 with a 2 × 2 m hole in the middle (8 triangles, not closed)."""
    outer = [(-2, -2), (2, -2), (2, 2), (-2, 2)]
    inner = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    vertices = np.array([(x, y, 0.0) for x, y in outer + inner])
    faces = []
    for i in range(4):
        j = (i + 1) % 4
        faces += [(i, j, 4 + j), (i, 4 + j, 4 + i)]
    return trimesh.Trimesh(vertices, np.array(faces), process=False)


def test_raycast_ray_through_hole_passes_and_frame_blocks():
    scene = Scene.from_trimesh(_square_with_hole())
    starts = np.array([[0.0, 0.0, -3.0], [1.5, 1.5, -3.0]])
    ends = np.array([[0.0, 0.0, 3.0], [1.5, 1.5, 3.0]])
    assert scene.occluded_segments(starts, ends).tolist() == [False, True]


def test_raycast_many_bodies_and_degenerate_faces_are_handled():
    a = trimesh.creation.box(extents=(1, 1, 1))
    b = trimesh.creation.box(extents=(1, 1, 1))
    b.apply_translation((3.0, 0.0, 0.0))
    merged = trimesh.util.concatenate([a, b])
    n = len(merged.vertices)
    vertices = np.vstack([merged.vertices, [[10, 10, 10], [11, 10, 10], [12, 10, 10]]])
    faces = np.vstack([merged.faces, [[0, 0, 1], [n, n + 1, n + 2]]])  # a repeated index and a collinear triple
    scene = Scene(vertices, faces)
    assert scene.n_degenerate_dropped == 2
    assert scene.n_faces == len(merged.faces)
    starts = np.array([[-5.0, 0.0, 0.0], [1.5, 0.0, -5.0], [11.0, 10.0, 5.0]])
    ends = np.array([[5.0, 0.0, 0.0], [1.5, 0.0, 5.0], [11.0, 10.0, -5.0]])
    # Through both boxes; between them; through the (dropped) degenerate sliver.
    assert scene.occluded_segments(starts, ends).tolist() == [True, False, False]


@pytest.mark.parametrize("stray", ["unreferenced", "on a degenerate face"])
def test_a_stray_vertex_sets_neither_the_scene_size_nor_its_epsilon(stray):
    # A 10 cm thick wall, a landmark 5 cm behind it: with the epsilon sized by a vertex 5 km away (0.5 m) the wall
    # stopped occluding; and the degenerate-face threshold grew with it, dropping small real faces.
    wall = trimesh.creation.box(extents=(0.1, 4.0, 4.0))
    tiny = trimesh.creation.box(extents=(1e-4, 1e-4, 1e-4))  # faces of 1e-8 m²: real, if small
    tiny.apply_translation((0.0, 1.0, 1.0))
    mesh = trimesh.util.concatenate([wall, tiny])
    vertices = np.vstack([mesh.vertices, [[5000.0, 0.0, 0.0]]])
    far = len(vertices) - 1
    faces = mesh.faces if stray == "unreferenced" else np.vstack([mesh.faces, [[0, 0, far]]])
    clean, dirty = Scene(mesh.vertices, mesh.faces), Scene(vertices, faces)
    assert dirty.diameter == clean.diameter and dirty.surface_epsilon == clean.surface_epsilon
    assert dirty.n_faces == len(mesh.faces) and dirty.checksum == clean.checksum
    start, end = np.array([[-0.1, 0.0, 0.0]]), np.array([[3.0, 0.0, 0.0]])
    assert dirty.occluded_segments(start, end).tolist() == [True]


def test_raycast_far_from_origin_is_as_precise_as_near_it(wall_scene):
    rng = np.random.default_rng(2)
    starts = rng.uniform(-4, 4, size=(2000, 3))
    ends = rng.uniform(-4, 4, size=(2000, 3))
    offset = np.array([6.4e6, -2.1e6, 3.3e5])  # Earth-radius-sized coordinates
    far = Scene(wall_scene.vertices + offset, wall_scene.faces)
    np.testing.assert_array_equal(
        wall_scene.occluded_segments(starts, ends), far.occluded_segments(starts + offset, ends + offset)
    )


def test_raycast_threaded_batch_matches_single_thread(wall_scene):
    rng = np.random.default_rng(3)
    n = 3 * _PARALLEL_MIN_RAYS
    starts = rng.uniform(-4, 4, size=(n, 3))
    ends = rng.uniform(-4, 4, size=(n, 3))
    single = wall_scene.occluded_segments(starts, ends, threads=1)
    assert 0.05 < single.mean() < 0.95
    np.testing.assert_array_equal(wall_scene.occluded_segments(starts, ends), single)


def test_raycast_default_epsilon_is_relative_to_scene_size(wall_scene):
    assert wall_scene.surface_epsilon == pytest.approx(1e-4 * np.sqrt(0.1**2 + 4**2 + 4**2))
    big = Scene(wall_scene.vertices * 1000.0, wall_scene.faces)
    assert big.surface_epsilon == pytest.approx(1000.0 * wall_scene.surface_epsilon)


def test_raycast_checksum_is_stable_and_content_based(wall_scene):
    same = Scene(np.array(wall_scene.vertices), np.array(wall_scene.faces))
    moved = Scene(wall_scene.vertices + 1.0, wall_scene.faces)
    assert same.checksum == wall_scene.checksum
    assert moved.checksum != wall_scene.checksum


@pytest.mark.parametrize(
    ("vertices", "faces", "field"),
    [
        (np.zeros((0, 3)), np.zeros((0, 3), dtype=int), "mesh"),
        (np.eye(3), np.array([[0, 1, 5]]), "mesh.faces"),
        (np.array([[0, 0, 0], [1, 0, np.nan], [0, 1, 0]]), np.array([[0, 1, 2]]), "mesh.vertices"),
        (np.eye(3), np.array([[0, 1]]), "mesh.faces"),
        (np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]]), np.array([[0, 1, 2]]), "mesh"),
    ],
    ids=["empty", "index-out-of-range", "nan-vertex", "two-column-faces", "only-degenerate"],
)
def test_raycast_bad_mesh_raises_invalid_input(vertices, faces, field):
    with pytest.raises(InvalidInput) as err:
        Scene(vertices, faces)
    assert err.value.field == field


def test_surface_epsilon_takes_numpy_numbers(wall_scene):
    scene = Scene(wall_scene.vertices, wall_scene.faces, np.float32(0.01))
    assert scene.surface_epsilon == pytest.approx(0.01)
