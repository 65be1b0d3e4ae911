"""The compact binary form of pose batches over zenoh, for batches where JSON costs more than the scoring.

Request, encoding ``application/octet-stream;lidia.PoseBatch.f64le.v1``::

    b"LPB1" | u32 LE header length H | H bytes of UTF-8 JSON header | zero padding to a multiple of 8 |
    B × k little-endian float64, one row per pose

The header holds ``layout`` (``"T_cw"``: 16 numbers row-major; ``"q_cw_t_cw"``: qw qx qy qz tx ty tz;
``"ros"``: x y z qx qy qz qw, the camera's pose in the map), ``n`` (B), and the request's other fields:
``lights``, ``camera_frame``, ``metric``, ``perturbation`` (default ``"camera"``), ``lighting`` (default
``"side"``), ``visibility`` (default ``"exact"``). Landmark ids are not available in this form.

Response, encoding ``application/octet-stream;lidia.QualityBatch.f64le.v1``: the same framing with magic
``b"LQB1"``, a header with ``map_id``, ``map_checksum``, ``occlusion_modelled``, ``options``, ``camera_frame``,
``n``, ``lighting_applied`` and ``columns`` = [lidia, fif, n_fov, n_geo, n_lidia] (and ``graded`` when the map
has normals), then ``inside_mesh`` (1.0 where the camera centre is inside a closed part of the mesh, else 0.0),
then B × len(columns) float64 (−inf for a rank-deficient log-det).
"""

from __future__ import annotations

import json
import struct

import numpy as np
from pydantic import Field

from lidia_core import InvalidInput, ScoreResult
from lidia_core.jsonio import loads
from lidia_service.schemas import (
    POSE_LAYOUTS,
    CameraFrame,
    Integer,
    Lighting,
    LightSpec,
    Metric,
    Options,
    Perturbation,
    Strict,
    Visibility,
)

POSE_BATCH_ENCODING = "application/octet-stream;lidia.PoseBatch.f64le.v1"
QUALITY_BATCH_ENCODING = "application/octet-stream;lidia.QualityBatch.f64le.v1"
RESULT_COLUMNS = ("lidia", "fif", "n_fov", "n_geo", "n_lidia")
_MAX_HEADER = 1 << 20


class PoseBatchHeader(Strict):
    layout: str = Field(pattern="^(T_cw|q_cw_t_cw|ros)$")
    n: Integer = Field(ge=0)
    lights: list[LightSpec] = []
    camera_frame: CameraFrame = "optical"
    metric: Metric = "trace"
    perturbation: Perturbation = "camera"
    lighting: Lighting = "side"
    visibility: Visibility = "exact"


def _frame(magic: bytes, header: dict, values: np.ndarray) -> bytes:
    head = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
    pad = (-(8 + len(head))) % 8
    return (
        magic + struct.pack("<I", len(head)) + head + b"\0" * pad + np.ascontiguousarray(values, dtype="<f8").tobytes()
    )


def _unframe(payload: bytes, magic: bytes, what: str) -> tuple[dict, memoryview]:
    if len(payload) < 8 or payload[:4] != magic:
        raise InvalidInput("payload", f"not a {what}: expected magic {magic!r}")
    (size,) = struct.unpack("<I", payload[4:8])
    if size > _MAX_HEADER or 8 + size > len(payload):
        raise InvalidInput("payload", f"{what} header length {size} does not fit the payload")
    header = loads(bytes(payload[8 : 8 + size]), "payload.header")
    start = 8 + size + ((-(8 + size)) % 8)
    return header, memoryview(payload)[start:]


def encode_pose_batch(layout: str, values: np.ndarray, **fields) -> bytes:
    """Build a PoseBatch payload; ``values`` is ``(B, k)`` for the layout, ``fields`` the header's other keys."""
    values = np.asarray(values, dtype=np.float64).reshape(-1, POSE_LAYOUTS[layout])
    return _frame(b"LPB1", {"layout": layout, "n": int(values.shape[0]), **fields}, values)


def decode_pose_batch(payload: bytes, check_count) -> tuple[PoseBatchHeader, np.ndarray]:
    """The header and the ``(B, k) float64`` rows of a PoseBatch payload (InvalidInput; ``check_count(B)`` raises
    TooLarge for a batch over its limit, before the rows are read)."""
    from lidia_service.schemas import parse_model

    raw_header, body = _unframe(payload, b"LPB1", "lidia.PoseBatch")
    header = parse_model(PoseBatchHeader, raw_header, "payload.header")
    check_count(header.n)
    k = POSE_LAYOUTS[header.layout]
    if len(body) != header.n * k * 8:
        raise InvalidInput("payload", f"expected {header.n} × {k} float64 after the header, got {len(body)} bytes")
    values = np.frombuffer(body, dtype="<f8").reshape(header.n, k).astype(np.float64)
    return header, values


def encode_quality_batch(
    map_id: str, checksum: str, result: ScoreResult, options: Options, camera_frame: str, warnings: list | None = None
) -> bytes:
    columns = [result.lidia, result.fif, result.n_fov, result.n_geo, result.n_lidia]
    names = list(RESULT_COLUMNS)
    if result.graded is not None:
        columns.append(result.graded)
        names.append("graded")
    inside = result.inside_mesh if result.inside_mesh is not None else np.zeros(len(result), dtype=bool)
    columns.append(inside.astype(np.float64))
    names.append("inside_mesh")
    table = np.stack(columns, axis=1).astype(np.float64)
    header = {"map_id": map_id, "map_checksum": checksum, "occlusion_modelled": result.occlusion_modelled,
              "options": options.model_dump(), "camera_frame": camera_frame, "n": len(result), "columns": names,
              "warnings": list(warnings or []), "lighting_applied": result.lighting}  # fmt: skip
    return _frame(b"LQB1", header, table)


def decode_quality_batch(payload: bytes) -> tuple[dict, np.ndarray]:
    """The header and the ``(B, 5) float64`` table of a QualityBatch payload."""
    header, body = _unframe(payload, b"LQB1", "lidia.QualityBatch")
    table = np.frombuffer(body, dtype="<f8").reshape(int(header["n"]), len(header["columns"]))
    return header, table
