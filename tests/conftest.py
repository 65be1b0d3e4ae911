"""Small scenes whose answers are known by hand, shared by the tests."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lidia_core import Camera, Scene
from tests.scenes import grid_on_face

# The suite runs with `--dist loadfile --no-loadscope-reorder`: a module stays on one worker, and each worker,
# when it runs low, takes the next module in collection order. The modules that take longest come first (longest
# first), so that none of them is left running alone at the end while the other cores idle (the README's blocks
# run one after the other, for about two minutes).
LONG_MODULES = (
    "tests/test_readme.py",
    "tests/service/test_docker.py",
    "tests/core/evaluation/test_pipeline.py",
    "tests/cli/test_serve_cli.py",
    "tests/service/test_replica_processes.py",
    "tests/cli/test_view_cli.py",
    "tests/cli/test_first_hour_cli.py",
    "tests/cluster/test_dask_sweep.py",
    "tests/view/test_view_browser.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {module: i for i, module in enumerate(LONG_MODULES)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))  # stable: the rest in order


@pytest.fixture
def square_camera() -> Camera:
    """100 × 100 px, f = 50 px: a 90° field of view."""
    return Camera(fx=50.0, fy=50.0, cx=50.0, cy=50.0, width=100, height=100)


@pytest.fixture
def cube_scene() -> Scene:
    """A closed cube of side 2 centred at the origin."""
    return Scene.from_trimesh(trimesh.creation.box(extents=(2.0, 2.0, 2.0)))


@pytest.fixture
def cube_faces() -> dict[str, np.ndarray]:
    """25 landmarks on the interior of each face of the cube of ``cube_scene``."""
    return {
        "+x": grid_on_face(0, 1.0),
        "-x": grid_on_face(0, -1.0),
        "+y": grid_on_face(1, 1.0),
        "-y": grid_on_face(1, -1.0),
        "+z": grid_on_face(2, 1.0),
        "-z": grid_on_face(2, -1.0),
    }


@pytest.fixture
def plate_over_floor() -> tuple[Scene, np.ndarray, np.ndarray]:
    """A 10 × 10 m floor (a thin slab, top at z = 0) and a 2 × 2 m plate hovering at z = 1 over the origin.

    Returns the scene, floor landmarks right under the plate (|x|, |y| <= 0.8) and floor landmarks far from it.
    """
    floor = trimesh.creation.box(extents=(10.0, 10.0, 0.1))
    floor.apply_translation((0.0, 0.0, -0.05))
    plate = trimesh.creation.box(extents=(2.0, 2.0, 0.05))
    plate.apply_translation((0.0, 0.0, 1.0))
    scene = Scene.from_trimesh(trimesh.util.concatenate([floor, plate]))
    under = grid_on_face(2, 0.0, n=5, half=0.8)
    far = grid_on_face(2, 0.0, n=5, half=0.8) + np.array([3.5, 3.5, 0.0])
    return scene, under, far


@pytest.fixture
def wall_scene() -> Scene:
    """A 4 m × 4 m wall, 0.1 m thick, in the plane x = 0 (from y, z = -2 … 2)."""
    wall = trimesh.creation.box(extents=(0.1, 4.0, 4.0))
    return Scene.from_trimesh(wall)
