"""Write the README's example files into ``examples/`` (a rerun writes the same bytes).

    .venv/bin/python examples/make_examples.py            # into examples/
    .venv/bin/python examples/make_examples.py OUT_DIR    # elsewhere (the freshness test does)

The scene is the demo spacecraft (``lidia_core.demo.spacecraft_mesh``): world frame, metres, origin at the bus's
centre. Every file below describes that one scene:

- ``craft.ply``: its mesh; ``landmarks.csv`` (x,y,z,id) and ``points.npy`` ((L, 3) float64): landmarks on it;
- ``camera.json``: the demo camera (640 × 480, f = 500 px);
- ``poses.json`` (the wire format: one ring pose in each of the three forms), ``poses_ros.csv`` (x,y,z,qx,qy,qz,qw,
  T_wc), ``poses_colmap.csv`` (qw,qx,qy,qz,tx,ty,tz, T_cw), ``poses.npz`` (``T_cw`` (B, 4, 4)): eight poses on a
  ring 14 m out, 4 m up, looking at the centre (the CSV and NPZ files hold the same eight);
- ``lights.json`` (a sun from +x), ``lights_headlamp.json`` (a spotlight on the camera), ``lights_sun_headlamp.json``
  (both), ``lights_none.json`` (no light at all: nothing is lit);
- ``colmap/text/`` and ``colmap/sparse/0/``: the same COLMAP model, text and binary, written by pycolmap: twelve
  images on the ring, a PINHOLE camera, the landmarks each image sees (field of view and occlusion by the mesh)
  with their projections plus 0.3 px of seeded noise, points seen by fewer than two images left out;
- ``zenoh.json5``: a zenoh config (peer, loopback, no scouting) for ``lidia serve --zenoh-config``.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np

N_LANDMARKS = 600
SEED = 11
RING = 8
COLMAP_IMAGES = 12
NOISE_PX = 0.3


def _ring(n: int) -> np.ndarray:
    from lidia_core.demo import demo_ring

    return demo_ring(n)  # (n, 4, 4) T_cw, 14 m out, 4 m up


def _wire_pose(T_cw: np.ndarray, form: str) -> dict:
    from lidia_core.geometry import invert_pose, matrix_to_quat_wxyz

    if form == "T_cw":
        return {"T_cw": np.round(T_cw, 12).tolist()}
    if form == "q_cw":
        return {"q_cw": _r(matrix_to_quat_wxyz(T_cw[:3, :3])), "t_cw": _r(T_cw[:3, 3])}
    T_wc = invert_pose(T_cw[None])[0]
    w, x, y, z = matrix_to_quat_wxyz(T_wc[:3, :3])
    p = T_wc[:3, 3]
    return {"position": dict(zip("xyz", _r(p))), "orientation": dict(zip("xyzw", _r([x, y, z, w])))}


def _r(values) -> list[float]:
    return [round(float(v), 12) + 0.0 for v in values]  # + 0.0: no "-0.0" in the files


def _write_json(path: Path, document) -> None:
    path.write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")


def _observations(points: np.ndarray, mesh, T_cw: np.ndarray, camera) -> list[np.ndarray]:
    """Per image, the indices of the landmarks in its field of view and not occluded (L, 3) → [(k,) int]."""
    from lidia_core import LandmarkMap, Scene, Spotlight, score

    # A camera-mounted light with a 180° half-angle lights exactly what the camera sees: P_LIDIA = P_geo.
    eye = Spotlight.from_degrees((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 180.0, frame="camera")
    landmarks = LandmarkMap(points, ids=np.arange(len(points)))
    r = score(landmarks, Scene.from_trimesh(mesh), camera, T_cw, [eye], include_landmark_ids=True)
    return [np.sort(np.asarray(ids, dtype=np.int64)) for ids in r.lidia_ids]


def write_colmap(out: Path, points: np.ndarray, mesh, camera) -> None:
    """The same model twice: ``out/text`` (cameras/images/points3D.txt) and ``out/sparse/0`` (.bin)."""
    import pycolmap

    T_cw = _ring(COLMAP_IMAGES)
    seen = _observations(points, mesh, T_cw, camera)
    counts = np.bincount(np.concatenate(seen), minlength=len(points))
    keep = counts >= 2
    rng = np.random.default_rng(SEED)

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=camera.width, height=camera.height,
                          params=[camera.fx, camera.fy, camera.cx, camera.cy], camera_id=1)  # fmt: skip
    rec.add_camera_with_trivial_rig(cam)
    point_ids = {}
    for i in np.flatnonzero(keep):
        point_ids[int(i)] = rec.add_point3D(points[i], pycolmap.Track(), np.array([200, 200, 200], np.uint8))
    for k, (T, idx) in enumerate(zip(T_cw, seen)):
        idx = idx[keep[idx]]
        X_c = points[idx] @ T[:3, :3].T + T[:3, 3]
        uv = np.stack([camera.fx * X_c[:, 0] / X_c[:, 2] + camera.cx, camera.fy * X_c[:, 1] / X_c[:, 2] + camera.cy], 1)
        uv = uv + rng.normal(0.0, NOISE_PX, uv.shape)
        image = pycolmap.Image(name=f"ring_{k:02d}.png", keypoints=uv, camera_id=1, image_id=k + 1)
        rotation = pycolmap.Rotation3d(T[:3, :3])
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(rotation, T[:3, 3]))
        for j, i in enumerate(idx):
            rec.add_observation(point_ids[int(i)], pycolmap.TrackElement(k + 1, j))
    rec.update_point_3d_errors()
    (out / "text").mkdir(parents=True, exist_ok=True)
    (out / "sparse" / "0").mkdir(parents=True, exist_ok=True)
    rec.write_text(str(out / "text"))
    rec.write_binary(str(out / "sparse" / "0"))


def main(out: Path) -> None:
    import trimesh

    from lidia_core.demo import demo_camera, spacecraft_mesh

    out.mkdir(parents=True, exist_ok=True)
    mesh = spacecraft_mesh()
    (out / "craft.ply").write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
    points, _ = trimesh.sample.sample_surface(mesh, N_LANDMARKS, seed=SEED)
    points = np.round(np.asarray(points, dtype=np.float64), 6)  # what the CSV holds, to the digit
    np.save(out / "points.npy", points)
    with open(out / "landmarks.csv", "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(["x", "y", "z", "id"])
        writer.writerows([f"{x:.6f}", f"{y:.6f}", f"{z:.6f}", 1000 + i] for i, (x, y, z) in enumerate(points))
    camera = demo_camera()
    _write_json(out / "camera.json", camera.to_dict())

    T_cw = _ring(RING)
    forms = ("ros", "q_cw", "T_cw")
    _write_json(out / "poses.json", {"poses": [_wire_pose(T_cw[k], forms[k % 3]) for k in range(RING)],
                                     "camera_frame": "optical"})  # fmt: skip
    with open(out / "poses_ros.csv", "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(["x", "y", "z", "qx", "qy", "qz", "qw"])
        for T in T_cw:
            p = _wire_pose(T, "ros")
            writer.writerow([p["position"][k] for k in "xyz"] + [p["orientation"][k] for k in "xyzw"])
    with open(out / "poses_colmap.csv", "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(["qw", "qx", "qy", "qz", "tx", "ty", "tz"])
        for T in T_cw:
            p = _wire_pose(T, "q_cw")
            writer.writerow(p["q_cw"] + p["t_cw"])
    np.savez(out / "poses.npz", T_cw=T_cw)

    sun = {"type": "sun", "direction": [-1.0, 0.0, 0.0]}
    headlamp = {"type": "spot", "position": [0, 0, 0], "direction": [0, 0, 1], "half_angle_deg": 20,
                "frame": "camera", "intensity": 20.0}  # fmt: skip
    _write_json(out / "lights.json", {"lights": [sun]})
    _write_json(out / "lights_headlamp.json", {"lights": [headlamp]})
    _write_json(out / "lights_sun_headlamp.json", {"lights": [sun, headlamp]})
    _write_json(out / "lights_none.json", {"lights": []})
    (out / "zenoh.json5").write_text(
        "// A zenoh config for `lidia serve --zenoh-config`: a peer on loopback, no scouting.\n"
        "{\n"
        '  mode: "peer",\n'
        '  listen: { endpoints: ["tcp/127.0.0.1:7447"] },\n'
        "  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },\n"
        "}\n",
        encoding="utf-8",
    )
    write_colmap(out / "colmap", points, mesh, camera)


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent)
