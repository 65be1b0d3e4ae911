"""A camera inside a closed part of the mesh: flagged per scored pose, refused as a best-view position or a plan
endpoint; an open surface encloses nothing."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lidia_core import Camera, LandmarkMap, Scene, Sun, best_view, look_at_T_cw, score
from lidia_core.errors import InvalidInput
from lidia_core.planning import plan_in_box, plan_on_sphere

CAMERA = Camera(fx=100.0, fy=100.0, cx=100.0, cy=100.0, width=200, height=200)


def two_bodies() -> Scene:
    """A closed 2 m cube at the origin, a closed 1 m cube at x = 5, and an open 4 × 4 m sheet at z = -3."""
    a = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    b = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    b.apply_translation((5.0, 0.0, 0.0))
    v = np.array([[-2.0, -2.0, -3.0], [2.0, -2.0, -3.0], [2.0, 2.0, -3.0], [-2.0, 2.0, -3.0]])
    sheet = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    return Scene.from_trimesh(trimesh.util.concatenate([a, b, sheet]))


def test_inside_closed_by_parity_whatever_the_winding():
    scene = two_bodies()
    points = np.array([[0.0, 0.0, 0.0], [0.9, -0.9, 0.9], [5.2, 0.1, -0.3], [1.1, 0.0, 0.0], [3.0, 0.0, 0.0],
                       [0.0, 0.0, -2.9], [0.0, 0.0, -3.1], [8.0, 8.0, 8.0]])  # fmt: skip
    expected = [True, True, True, False, False, False, False, False]
    assert scene.inside_closed(points).tolist() == expected
    flipped = Scene(scene.vertices, scene.faces[:, ::-1])  # every face wound the other way
    assert flipped.inside_closed(points).tolist() == expected


def test_score_flags_poses_inside_the_mesh():
    scene = two_bodies()
    landmarks = LandmarkMap(np.array([[0.0, 0.0, 1.0], [5.0, 0.0, 0.5], [0.5, 0.5, -3.0]]))
    eyes = np.array([[0.2, 0.1, 0.3], [0.0, 0.0, 6.0], [5.1, 0.0, 0.0], [0.0, 0.0, -5.0]])
    r = score(landmarks, scene, CAMERA, look_at_T_cw(eyes, [0.0, 0.0, 0.0]), [Sun((0.0, 0.0, -1.0))])
    assert r.inside_mesh.tolist() == [True, False, True, False]
    no_mesh = score(landmarks, None, CAMERA, look_at_T_cw(eyes, [0.0, 0.0, 0.0]), [])
    assert no_mesh.inside_mesh.tolist() == [False] * 4


def test_best_view_and_plans_refuse_positions_inside_the_mesh():
    scene = two_bodies()
    landmarks = LandmarkMap(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    with pytest.raises(InvalidInput, match="inside a closed part") as err:
        best_view(landmarks, scene, CAMERA, [0.1, 0.2, -0.3], n_directions=10)
    assert err.value.field == "position"
    best_view(landmarks, scene, CAMERA, [0.0, 0.0, -2.5], n_directions=10)  # between the cube and the open sheet
    with pytest.raises(InvalidInput) as err:
        plan_in_box(landmarks, scene, CAMERA, [], [-8.0] * 3, [8.0] * 3, [0.0, 0.0, 6.0], [5.0, 0.2, 0.1],
                    iterations=5)  # fmt: skip
    assert err.value.field == "goal"
    with pytest.raises(InvalidInput) as err:  # a sphere of radius 0.5 about the origin lies inside the cube
        plan_on_sphere(landmarks, scene, CAMERA, [], [0.0, 0.0, 0.0], 0.5, [0.0, 1.0, 0.0], [0.0, -1.0, 0.0],
                       iterations=5)  # fmt: skip
    assert err.value.field == "start"


def test_plan_that_finds_nothing_says_why():
    scene = two_bodies()
    landmarks = LandmarkMap(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    r = plan_in_box(landmarks, scene, CAMERA, [], [-8.0] * 3, [8.0] * 3, [-6.0, 0.0, 0.0], [7.0, 0.0, 0.0],
                    iterations=3, step=0.5)  # fmt: skip
    assert not r.found and "3 iterations" in r.reason
    found = plan_in_box(landmarks, scene, CAMERA, [], [-8.0] * 3, [8.0] * 3, [-6.0, 0.0, 4.0], [-6.0, 0.5, 4.0],
                        iterations=3)  # fmt: skip
    assert found.found and found.reason is None


def test_a_box_missing_a_face_encloses_nothing():
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    top = np.flatnonzero(box.face_normals[:, 2] > 0.5)
    opened = Scene(box.vertices, np.delete(box.faces, top, axis=0))  # ten faces, open at the top
    assert opened.inside_closed([[0.0, 0.0, 0.0]]).tolist() == [False]
    assert Scene(box.vertices, box.faces).inside_closed([[0.0, 0.0, 0.0]]).tolist() == [True]
