"""examples/ is what examples/make_examples.py writes, and its files mean what the script says."""

from __future__ import annotations

import runpy

import numpy as np

from lidia_cli.files import read_pose_arrays
from tests.scenes import EXAMPLES


def test_examples_are_fresh(tmp_path):
    runpy.run_path(str(EXAMPLES / "make_examples.py"), run_name="examples")["main"](tmp_path)
    written = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    committed = sorted(p.relative_to(EXAMPLES) for p in EXAMPLES.rglob("*") if p.is_file() and p.suffix != ".py")
    assert written == committed
    for rel in written:
        if rel.suffix == ".npz":  # a zip archive carries its write time: compare the arrays
            with np.load(tmp_path / rel) as new, np.load(EXAMPLES / rel) as old:
                assert new.files == old.files and all(np.array_equal(new[k], old[k]) for k in new.files)
        else:
            assert (tmp_path / rel).read_bytes() == (EXAMPLES / rel).read_bytes(), f"{rel} is stale: rerun the script"


def test_example_poses_are_the_same_poses_in_every_file():
    T = {}
    for name in ("poses.json", "poses_ros.csv", "poses_colmap.csv", "poses.npz"):
        T[name], _ = read_pose_arrays(EXAMPLES / name)
    for name, T_cw in T.items():
        np.testing.assert_allclose(T_cw, T["poses.npz"], atol=1e-9, err_msg=name)
    centres = -np.einsum("bji,bj->bi", T["poses.npz"][:, :3, :3], T["poses.npz"][:, :3, 3])
    np.testing.assert_allclose(np.linalg.norm(centres[:, :2], axis=1), 14.0, atol=1e-9)  # the ring, 14 m out
    np.testing.assert_allclose(centres[:, 2], 4.0, atol=1e-9)
    axes = T["poses.npz"][:, 2, :3]  # each camera's optical axis looks at the origin
    np.testing.assert_allclose(axes, -centres / np.linalg.norm(centres, axis=1, keepdims=True), atol=1e-9)
