"""Pose, light and result files of the CLI, turned into (and out of) the service's wire format.

Poses files, by extension:

- ``.json``: a request object with at least ``poses`` (and optionally ``camera_frame``, ``lights``, options);
- ``.csv``: a header and one pose per row, either ROS ``x,y,z,qx,qy,qz,qw`` (T_wc) or COLMAP
  ``qw,qx,qy,qz,tx,ty,tz`` (T_cw); other columns are refused;
- ``.npz``: exactly one of ``T_cw`` (B, 4, 4), ``T_wc`` (B, 4, 4), or ``q_cw`` (B, 4: w, x, y, z) with ``t_cw`` (B, 3).

Results, by extension of ``--out``: ``.json`` (the response document), ``.csv`` (a row per pose), ``.npz``.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from lidia_core import InvalidInput
from lidia_core.geometry import invert_pose
from lidia_core.ingest import check_file
from lidia_service.settings import Settings

ROS_COLUMNS = ("x", "y", "z", "qx", "qy", "qz", "qw")
COLMAP_COLUMNS = ("qw", "qx", "qy", "qz", "tx", "ty", "tz")


def _check(path: Path, what: str = "input") -> Path:
    return check_file(path, Settings().max_upload_bytes, what)


def _json(path: Path, what: str = "input"):
    from lidia_core.jsonio import loads

    return loads(_check(path, what).read_bytes(), str(path))  # outside a try: a missing file says so


def read_poses_file(path: Path, camera_frame: str | None = None) -> dict:
    """A request document (a dict in the wire format) holding the poses of ``path``: the poses of a JSON file as
    they are, those of a CSV or NPZ file as ``T_cw`` matrices (see :func:`read_pose_arrays`)."""
    T_cw, doc = read_pose_arrays(path, camera_frame)
    if "poses" not in doc:
        doc["poses"] = [{"T_cw": T.tolist()} for T in T_cw]
    return doc


def read_pose_arrays(path: Path, camera_frame: str | None = None) -> tuple[np.ndarray, dict]:
    """The poses of a poses file as world-to-camera (optical) matrices ``(B, 4, 4) float64``, and the file's
    request fields besides its poses (``camera_frame``; a JSON file's lights and options as written, its poses
    too, validated). CSV and NPZ files go to arrays directly, with the wire format's checks."""
    from lidia_service.schemas import QualityRequest, parse_model, poses_to_T_cw

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".json":
        doc = _json(path, "poses")
        if not isinstance(doc, dict) or "poses" not in doc:
            raise InvalidInput(str(path), 'a poses file is a JSON object with "poses"')
        if camera_frame is not None:
            if "camera_frame" in doc and doc["camera_frame"] != camera_frame:
                raise InvalidInput(
                    str(path), f"camera_frame {doc['camera_frame']!r} conflicts with --camera-frame {camera_frame}"
                )
            doc["camera_frame"] = camera_frame
        request = parse_model(QualityRequest, doc, str(path))
        return poses_to_T_cw(request.poses, request.camera_frame), doc
    frame = camera_frame or "optical"
    if suffix == ".csv":
        T_cw = _poses_from_csv(path, frame)
    elif suffix == ".npz":
        T_cw = _poses_from_npz(path, frame)
    else:
        raise InvalidInput(str(path), f"unsupported poses file type {suffix!r} (use .json, .csv or .npz)")
    return T_cw, {"camera_frame": frame}


def _poses_from_csv(path: Path, camera_frame: str) -> np.ndarray:
    from lidia_service.schemas import T_cw_from_layout

    try:
        text = _check(path, "poses").read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InvalidInput(str(path), "not a text file") from None
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise InvalidInput(str(path), "empty")
    header = tuple(c.strip() for c in rows[0])
    if set(header) == set(ROS_COLUMNS) and len(header) == 7:
        layout, columns = "ros", ROS_COLUMNS
    elif set(header) == set(COLMAP_COLUMNS) and len(header) == 7:
        layout, columns = "q_cw_t_cw", COLMAP_COLUMNS
    else:
        raise InvalidInput(
            f"{path}:1",
            f"header must name {','.join(ROS_COLUMNS)} (ROS T_wc) or {','.join(COLMAP_COLUMNS)} (COLMAP T_cw)",
        )
    order = [header.index(c) for c in columns]  # the file's columns in the layout's order
    values, lines = [], []
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or not any(c.strip() for c in row):
            continue
        if len(row) != 7:
            raise InvalidInput(f"{path}:{lineno}", f"expected 7 columns, got {len(row)}")
        try:
            numbers = [float(c) for c in row]
        except ValueError:
            raise InvalidInput(f"{path}:{lineno}", "not a number") from None
        values.append([numbers[k] for k in order])
        lines.append(lineno)
    values = np.array(values, dtype=np.float64).reshape(-1, 7)
    try:
        return T_cw_from_layout(layout, values, camera_frame)
    except InvalidInput as exc:  # "poses[i]…" names the file's line
        i = int(exc.field.split("[", 1)[1].split("]", 1)[0])
        raise InvalidInput(f"{path}:{lines[i]}", str(exc).split(": ", 1)[1]) from None


def _poses_from_npz(path: Path, camera_frame: str) -> np.ndarray:
    from lidia_service.schemas import T_cw_from_layout

    try:
        with np.load(_check(path, "poses"), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError) as exc:
        raise InvalidInput(str(path), f"not a readable .npz file ({exc})") from None
    forms = [k for k in ("T_cw", "T_wc", "q_cw") if k in arrays]
    extra = sorted(set(arrays) - {"T_cw", "T_wc", "q_cw", "t_cw"})
    if len(forms) != 1 or extra or (("t_cw" in arrays) != (forms == ["q_cw"])):
        raise InvalidInput(str(path), f"expected exactly one of T_cw, T_wc or q_cw + t_cw; found {sorted(arrays)}")
    form = forms[0]
    try:
        if form == "q_cw":
            q, t = np.asarray(arrays["q_cw"], float), np.asarray(arrays["t_cw"], float)
            if q.ndim != 2 or q.shape[1] != 4 or t.shape != (q.shape[0], 3):
                raise InvalidInput(f"{path}: q_cw", f"expected q_cw (B, 4) and t_cw (B, 3), got {q.shape} and {t.shape}")
            return T_cw_from_layout("q_cw_t_cw", np.hstack([q, t]), camera_frame)
        T = np.asarray(arrays[form], float)
    except (TypeError, ValueError):
        raise InvalidInput(f"{path}: {form}", "not numbers") from None
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InvalidInput(f"{path}: {form}", f"expected (B, 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InvalidInput(f"{path}: {form}", "contains non-finite values")
    if form == "T_wc":
        if np.any(np.abs(T[:, 3] - (0.0, 0.0, 0.0, 1.0)) > 0):
            raise InvalidInput(f"{path}: T_wc", "the last row of each pose must be [0, 0, 0, 1]")
        T = invert_pose(T)
    return T_cw_from_layout("T_cw", T.reshape(-1, 16), camera_frame)


def read_lights_file(path: Path) -> list:
    """The ``lights`` list of a lights file (a JSON object with ``lights``, or a bare list)."""
    doc = _json(Path(path), "lights")
    if isinstance(doc, dict) and "lights" in doc:
        lights = doc["lights"]
    elif isinstance(doc, list):
        lights = doc
    else:
        raise InvalidInput(str(path), 'a lights file is a JSON object with "lights"')
    # Checked here, against the wire format and the core's lights, so that an error names this file.
    from lidia_service.schemas import LightsFile, lights_from_specs, parse_model

    specs = parse_model(LightsFile, {"lights": lights}, str(path)).lights
    lights_from_specs(specs, f"{path}: lights")
    return lights


def write_results(response, path: Path, suffix: str) -> None:
    """Write a QualityResponse as JSON, CSV or NPZ (by ``suffix``) to ``path``."""
    results = response.results
    if suffix == ".json":
        Path(path).write_text(response.model_dump_json(indent=2), encoding="utf-8")
    elif suffix == ".csv":
        with open(path, "w", newline="", encoding="utf-8") as fh:
            writer = csv.writer(fh)
            ids = response.options.include_landmark_ids
            graded = any(r.graded is not None for r in results)
            writer.writerow(["index", "lidia", "fif", "n_fov", "n_geo", "n_lidia"] + (["graded"] if graded else [])
                            + (["landmark_ids"] if ids else []) + ["inside_mesh"])  # fmt: skip
            for i, r in enumerate(results):
                row = [i, _num(r.lidia), _num(r.fif), r.n_fov, r.n_geo, r.n_lidia] + (
                    [_num(r.graded)] if graded else []
                )
                writer.writerow(row + ([" ".join(map(str, r.landmark_ids or []))] if ids else []) + [int(r.inside_mesh)])
    elif suffix == ".npz":
        arrays = {
            "lidia": np.array([_num(r.lidia) for r in results], float),
            "fif": np.array([_num(r.fif) for r in results], float),
            **{k: np.array([getattr(r, k) for r in results], np.int64) for k in ("n_fov", "n_geo", "n_lidia")},
            "inside_mesh": np.array([r.inside_mesh for r in results], bool),
        }
        if any(r.graded is not None for r in results):
            arrays["graded"] = np.array([_num(r.graded) for r in results], float)
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)
    else:
        raise InvalidInput("--out", f"unsupported result file type {suffix!r} (use .json, .csv or .npz)")


def _num(value: float | None) -> float:
    return -np.inf if value is None else value


def path_document(response, frame_id: str = "map") -> dict:
    """A planned path as a ``nav_msgs/Path``-shaped document, with the plan's figures beside it.

    ``poses[i].pose`` is the camera's ROS pose in ``frame_id`` (T_wc of the optical frame: z forward, x right,
    y down); ``T_cw`` (world-to-camera, row-major) and ``quality`` are per pose too.
    """
    return {
        "header": {"frame_id": frame_id},
        "poses": [{"header": {"frame_id": frame_id, "seq": i}, "pose": node.pose, "quality": node.quality,
                   "T_cw": node.T_cw} for i, node in enumerate(response.nodes)],  # fmt: skip
        "map_id": response.map_id,
        "map_checksum": response.map_checksum,
        "model": response.model,
        "found": response.found,
        "cost": response.cost,
        "length_m": response.length_m,
        "reason": response.reason,
    }


def write_path(response, path: Path, suffix: str) -> None:
    """Write a PlanResponse's path as JSON (:func:`path_document`) or CSV (``x,y,z,qx,qy,qz,qw,quality``, ROS)."""
    if suffix == ".json":
        Path(path).write_text(json.dumps(path_document(response), indent=2, allow_nan=False), encoding="utf-8")
    elif suffix == ".csv":
        with open(path, "w", newline="", encoding="utf-8") as fh:
            writer = csv.writer(fh)
            writer.writerow([*ROS_COLUMNS, "quality"])
            for node in response.nodes:
                p, o = node.pose["position"], node.pose["orientation"]
                writer.writerow([p["x"], p["y"], p["z"], o["x"], o["y"], o["z"], o["w"], node.quality])
    else:
        raise InvalidInput("--out", f"unsupported path file type {suffix!r} (use .json or .csv)")
