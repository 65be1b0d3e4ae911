"""Fixtures of the CLI's tests."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lidia_core import look_at_T_cw
from lidia_core.demo import demo_scene
from lidia_service.schemas import T_cw_to_wire


@pytest.fixture
def files(tmp_path):
    """The demo's landmarks, mesh and camera written as a user would have them, plus poses and lights files."""
    demo = demo_scene(n_landmarks=800, seed=3)
    np.save(tmp_path / "points.npy", demo.landmarks.points)
    demo.mesh.export(tmp_path / "craft.ply")
    (tmp_path / "camera.json").write_text(json.dumps(demo.camera.to_dict()))
    T = look_at_T_cw([[13.0, 2.0, 3.0], [-9.0, 9.0, 1.0], [0.0, -12.0, 6.0]], [0.0, 0.0, 0.0])
    wires = [T_cw_to_wire(t) for t in T]
    (tmp_path / "poses.json").write_text(json.dumps({"poses": [w["pose"] for w in wires]}))
    (tmp_path / "poses.csv").write_text("qw,qx,qy,qz,tx,ty,tz\n" + "".join(
        ",".join(map(repr, w["q_cw"] + w["t_cw"])) + "\n" for w in wires))  # fmt: skip
    np.savez(tmp_path / "poses.npz", T_wc=np.linalg.inv(T))
    (tmp_path / "lights.json").write_text(json.dumps({"lights": [{"type": "sun", "direction": [-1.0, 0.3, -0.2]}]}))
    return tmp_path, T, demo
