"""Reading maps from the outside world: COLMAP models, point files, meshes, camera files.

Frames and units: everything returned is in the *map* frame after ``scale`` (so metres when the scale is right).
The optional ``transform`` (4 × 4, a similarity) takes mesh coordinates into the map's coordinates, in the map's
own units; then ``scale`` multiplies landmarks and mesh alike.

Every failure raises :class:`~lidia_core.errors.InvalidInput` (or :class:`~lidia_core.errors.TooLarge`) whose
field names the file, and where it can, the field or line inside it.
"""

from __future__ import annotations

import json
import math
import os
import struct
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lidia_core.errors import InvalidInput, TooLarge
from lidia_core.geometry import Camera, as_finite_array
from lidia_core.headers import check_count, count_lines, count_occurrences, mesh_face_bound, npy_header, ply_counts
from lidia_core.landmarks import LandmarkMap
from lidia_core.raycast import Scene
from lidia_core.store import MapBundle

#: Default limit on the size of one input file.
MAX_FILE_BYTES = 2 << 30

#: Landmark and mesh coordinates (after scale) beyond ±this many metres are refused: far below where squares
#: overflow float64 (1.3e154), so distances, information and their sums stay finite.
MAX_MAP_COORDINATE = 1e9

#: Below this share of landmarks within δ of the mesh, ingest warns that map and mesh look misaligned.
LOW_CONSISTENCY_SHARE = 0.5

#: Default δ of the consistency check, relative to the mesh's bounding-box diagonal.
CONSISTENCY_DELTA_REL = 0.01

#: Landmarks per call of trimesh's closest-point query in the consistency check (bounds its memory).
CLOSEST_POINT_CHUNK = 8192

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".glb", ".gltf", ".off")
POINT_SUFFIXES = (".ply", ".npy", ".csv")


class IngestWarning(UserWarning):
    """Something the user should know about a map that is still ingested (distortion ignored, low consistency)."""


@dataclass(frozen=True)
class IngestOptions:
    """Options of every ingest.

    scale                  : multiplies landmarks and mesh (model units → metres), > 0
    transform              : (4, 4) similarity taking the mesh into the map's frame, or None
    sigma                  : bearing noise of the map, radians
    min_track_length       : COLMAP only: drop points seen in fewer images
    max_reprojection_error : COLMAP only: drop points with a larger mean reprojection error, pixels
    consistency_delta      : δ of the map/mesh consistency check, metres; None = 1 % of the mesh's diagonal
    surface_epsilon        : metres a ray skips at its landmark end; None = chosen from the map: twice the 90th
                             percentile of the landmarks' distances to the mesh, at least 1e-4 of its diagonal and
                             at most δ (landmarks from SfM lie off the surface by their noise, and one below its
                             own face must not count as hidden by it)
    max_file_bytes         : refuse larger input files
    max_landmarks          : refuse maps with more landmarks (read from the file's header where it has one,
                             before loading); None: no limit
    max_faces              : refuse meshes with more faces (likewise); None: no limit
    stop                   : called between chunks of the map/mesh consistency check (the long part of an
                             ingest); it raises to end the work early (a deadline); None: never
    """

    scale: float = 1.0
    transform: np.ndarray | None = None
    sigma: float = 1.0
    min_track_length: int = 0
    max_reprojection_error: float = math.inf
    consistency_delta: float | None = None
    surface_epsilon: float | None = None
    max_file_bytes: int = MAX_FILE_BYTES
    max_landmarks: int | None = None
    max_faces: int | None = None
    stop: Callable[[], None] | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not (isinstance(self.scale, (int, float)) and math.isfinite(self.scale) and self.scale > 0):
            raise InvalidInput("scale", f"must be a positive number, got {self.scale!r}")
        if self.transform is not None:
            object.__setattr__(self, "transform", check_similarity(self.transform))
        if not (isinstance(self.min_track_length, int) and self.min_track_length >= 0):
            raise InvalidInput("min_track_length", f"must be a non-negative integer, got {self.min_track_length!r}")
        if not (isinstance(self.max_reprojection_error, (int, float)) and self.max_reprojection_error > 0):
            raise InvalidInput("max_reprojection_error", f"must be positive, got {self.max_reprojection_error!r}")
        if self.consistency_delta is not None and not (
            isinstance(self.consistency_delta, (int, float)) and self.consistency_delta > 0
        ):
            raise InvalidInput(
                "consistency_delta", f"must be a positive number of metres, got {self.consistency_delta!r}"
            )


def similarity_from_text(text: str, field: str = "transform") -> np.ndarray:
    """A similarity from text: JSON (a 4 × 4 nested list) or 16 comma-separated numbers, row-major; ``(4, 4)``."""
    import json

    text = text.strip()
    if text.startswith("["):
        try:
            matrix = json.loads(text)
        except ValueError as exc:
            raise InvalidInput(field, f"not valid JSON ({exc})") from None
    else:
        try:
            numbers = [float(x) for x in text.split(",")]
        except ValueError:
            raise InvalidInput(field, "expected a JSON 4 × 4 or 16 comma-separated numbers") from None
        if len(numbers) != 16:
            raise InvalidInput(field, f"expected 16 numbers (a 4 × 4, row-major), got {len(numbers)}")
        matrix = np.array(numbers).reshape(4, 4)
    try:
        return check_similarity(matrix)
    except InvalidInput as exc:
        raise InvalidInput(field, str(exc).split(": ", 1)[-1]) from None


def check_similarity(transform) -> np.ndarray:
    """A 4 × 4 similarity (rotation × positive uniform scale, translation, last row 0 0 0 1), ``(4, 4) float64``."""
    T = as_finite_array(transform, "transform", (4, 4))
    if np.any(T[3] != (0.0, 0.0, 0.0, 1.0)):
        raise InvalidInput("transform", "the last row must be [0, 0, 0, 1]")
    A = T[:3, :3]
    s2 = np.trace(A.T @ A) / 3.0
    if not (s2 > 0 and np.allclose(A.T @ A, s2 * np.eye(3), rtol=1e-6, atol=1e-9 * s2) and np.linalg.det(A) > 0):
        raise InvalidInput("transform", "must be a rotation times a positive uniform scale (a similarity)")
    return T


def check_file(path: str | os.PathLike, max_bytes: int, what: str) -> Path:
    """An existing regular file no larger than ``max_bytes``, else InvalidInput / TooLarge naming it."""
    path = Path(path)
    if not path.is_file():
        raise InvalidInput(str(path), f"{what} file does not exist")
    size = path.stat().st_size
    if size > max_bytes:
        raise TooLarge(f"{path}: {what} file is {size} bytes, over the limit of {max_bytes}")
    if size == 0:
        raise InvalidInput(str(path), f"{what} file is empty")
    return path


# ----------------------------------------------------------------------------------------------------------------
# Cameras
# ----------------------------------------------------------------------------------------------------------------
def _prefixed(path: Path, exc: InvalidInput) -> InvalidInput:
    return InvalidInput(f"{path}: {exc.field}", str(exc).split(": ", 1)[-1])


def camera_from_dict(spec: dict, source: str = "camera") -> Camera:
    """A Camera from ``{"fx","fy","cx","cy","width","height"}`` or ``{"K": 3 × 3, "width", "height"}``."""
    if not isinstance(spec, dict):
        raise InvalidInput(source, "a camera is a JSON object")
    known = {"fx", "fy", "cx", "cy", "width", "height", "K", "model"}
    unknown = sorted(set(spec) - known)
    if unknown:
        raise InvalidInput(f"{source}.{unknown[0]}", "unknown camera field")
    for key in ("width", "height"):
        if key not in spec:
            raise InvalidInput(f"{source}.{key}", "missing")
    if "K" in spec:
        if any(k in spec for k in ("fx", "fy", "cx", "cy")):
            raise InvalidInput(source, "give either K or fx, fy, cx, cy, not both")
        return Camera.from_K(spec["K"], spec["width"], spec["height"])
    for key in ("fx", "fy", "cx", "cy"):
        if key not in spec:
            raise InvalidInput(f"{source}.{key}", "missing")
    return Camera(spec["fx"], spec["fy"], spec["cx"], spec["cy"], spec["width"], spec["height"])


def read_camera_json(path: str | os.PathLike, max_bytes: int = 1 << 20) -> Camera:
    """A Camera from a JSON file (see :func:`camera_from_dict`)."""
    path = check_file(path, max_bytes, "camera")
    from lidia_core.jsonio import loads

    spec = loads(path.read_bytes(), str(path))
    try:
        return camera_from_dict(spec)
    except InvalidInput as exc:
        raise _prefixed(path, exc) from None


def camera_from_colmap(cam) -> tuple[Camera, list[str]]:
    """A pinhole Camera from a pycolmap camera, with warnings for models whose distortion is dropped."""
    notes = []
    model = cam.model.name
    if model not in ("PINHOLE", "SIMPLE_PINHOLE"):
        notes.append(
            f"COLMAP camera {cam.camera_id} is {model}: its distortion is ignored (pinhole fx, fy, cx, cy used)"
        )
    camera = Camera(
        float(cam.focal_length_x), float(cam.focal_length_y), float(cam.principal_point_x),
        float(cam.principal_point_y), int(cam.width), int(cam.height),
    )  # fmt: skip
    return camera, notes


# ----------------------------------------------------------------------------------------------------------------
# COLMAP models
# ----------------------------------------------------------------------------------------------------------------
#: (file, smallest record in bytes) of COLMAP's binary model, for a sanity check of the counts in the headers.
_BINARY_MIN_RECORD = {"cameras.bin": 24, "images.bin": 64, "points3D.bin": 51}


def _check_binary_headers(model_dir: Path, max_landmarks: int | None = None) -> None:
    """Refuse binary files whose record count cannot fit in the file (truncated or garbage), before pycolmap
    would try to allocate for it."""
    for name, record in _BINARY_MIN_RECORD.items():
        path = model_dir / name
        size = path.stat().st_size
        if size < 8:
            raise InvalidInput(str(path), "truncated: shorter than its header")
        with open(path, "rb") as fh:
            (count,) = struct.unpack("<Q", fh.read(8))
        if count * record > size - 8:
            raise InvalidInput(str(path), f"truncated or not a COLMAP file: header says {count} records")
        if name == "points3D.bin":
            check_count(count, max_landmarks, "landmarks", str(path))


@dataclass(frozen=True, eq=False)
class ColmapModel:
    """Landmarks and cameras read from a COLMAP sparse model.

    points : (L, 3) float64, model frame and units; ids : (L,) int64 point3D ids
    track_lengths : (L,) int64; errors : (L,) float64 mean reprojection errors, pixels
    """

    points: np.ndarray
    ids: np.ndarray
    track_lengths: np.ndarray
    errors: np.ndarray
    cameras: dict
    n_images: int
    n_points_total: int
    notes: list[str] = field(default_factory=list)
    #: the registered images in image-id order: names ``[str]`` and world-to-camera poses ``(B, 4, 4) float64``
    image_names: list[str] = field(default_factory=list)
    image_T_cw: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))


def read_colmap(
    model_dir: str | os.PathLike, max_file_bytes: int = MAX_FILE_BYTES, max_landmarks: int | None = None
) -> ColmapModel:
    """Read a COLMAP sparse model folder, text or binary, with pycolmap; ``max_landmarks`` is checked from
    points3D's header (binary) or line count (text) before pycolmap reads it."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise InvalidInput(str(model_dir), "COLMAP model folder does not exist")
    kinds = [
        k for k in ("bin", "txt") if all((model_dir / f"{f}.{k}").is_file() for f in ("cameras", "images", "points3D"))
    ]
    if not kinds:
        missing = [
            f"{f}.bin|txt"
            for f in ("cameras", "images", "points3D")
            if not any((model_dir / f"{f}.{k}").is_file() for k in ("bin", "txt"))
        ]
        raise InvalidInput(
            str(model_dir / (missing[0] if missing else "cameras.bin")),
            "missing from the COLMAP model (need cameras, images and points3D, all .bin or all .txt)",
        )
    kind = kinds[0]
    for f in ("cameras", "images", "points3D"):
        check_file(model_dir / f"{f}.{kind}", max_file_bytes, "COLMAP")
    if kind == "bin":
        _check_binary_headers(model_dir, max_landmarks)
    else:
        text = model_dir / "points3D.txt"
        records = count_lines(text) - 1 - count_occurrences(text, b"#", at_line_start=True)
        check_count(records, max_landmarks, "landmarks (lines)", str(text))
    try:
        import pycolmap
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise InvalidInput("pycolmap", "pycolmap is needed to read COLMAP models") from exc
    try:
        recon = pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # pycolmap raises ValueError, IndexError, RuntimeError on malformed files
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InvalidInput(str(model_dir), f"malformed COLMAP {kind} model: {message}") from None
    items = list(recon.points3D.items())
    if not items:
        raise InvalidInput(str(model_dir / f"points3D.{kind}"), "the model has no 3D points")
    ids = np.array([pid for pid, _ in items], dtype=np.int64)
    points = np.array([p.xyz for _, p in items], dtype=np.float64)
    errors = np.array([p.error for _, p in items], dtype=np.float64)
    tracks = np.array([p.track.length() for _, p in items], dtype=np.int64)
    if not np.all(np.isfinite(points)):
        raise InvalidInput(str(model_dir / f"points3D.{kind}"), "contains non-finite coordinates")
    registered = sorted((i, im) for i, im in recon.images.items() if im.has_pose)
    T_cw = np.tile(np.eye(4), (len(registered), 1, 1))
    for k, (_, image) in enumerate(registered):
        T_cw[k, :3, :] = image.cam_from_world().matrix()
    return ColmapModel(points, ids, tracks, errors, dict(recon.cameras), recon.num_images(), len(items),
                       image_names=[im.name for _, im in registered], image_T_cw=T_cw)  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------
# Point files and meshes
# ----------------------------------------------------------------------------------------------------------------
def read_points(
    path: str | os.PathLike, max_file_bytes: int = MAX_FILE_BYTES, max_landmarks: int | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """Landmarks from a PLY point cloud, a ``.npy`` (L, 3) array of real numbers or a CSV ``x,y,z[,id]``
    (optional header). ``max_landmarks`` is checked from the header (PLY, NPY) or the line count (CSV) first.

    returns : points (L, 3) float64, ids (L,) int64 or None
    """
    path = check_file(path, max_file_bytes, "points")
    suffix = path.suffix.lower()
    ids = None
    if suffix == ".npy":
        shape, _ = npy_header(path)  # refuses lying shapes and complex or non-numeric dtypes before loading
        if len(shape) == 2 and shape[1] == 3:
            check_count(shape[0], max_landmarks, "landmarks", str(path))
        try:
            arr = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise InvalidInput(str(path), f"not a readable .npy array ({exc})") from None
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise InvalidInput(str(path), f"expected an (L, 3) array, got shape {arr.shape}")
        if not np.issubdtype(arr.dtype, np.number):
            raise InvalidInput(str(path), f"expected numbers, got dtype {arr.dtype}")
        points = arr.astype(np.float64)
    elif suffix == ".csv":
        with open(path, "rb") as fh:
            header = 0 if _all_numbers(fh.readline().decode("utf-8", "replace")) else 1
        check_count(count_lines(path) - 1 - header, max_landmarks, "landmarks (lines)", str(path))
        points, ids = _read_csv(path)
    elif suffix == ".ply":
        check_count(ply_counts(path).get("vertex", 0), max_landmarks, "landmarks", str(path))
        points = _load_trimesh(path, "points").vertices
        points = np.asarray(points, dtype=np.float64)
    else:
        raise InvalidInput(str(path), f"unsupported point file type {suffix!r} (use {', '.join(POINT_SUFFIXES)})")
    if points.shape[0] == 0:
        raise InvalidInput(str(path), "no points")
    check_count(points.shape[0], max_landmarks, "landmarks", str(path))
    bad = np.flatnonzero(~np.all(np.isfinite(points), axis=1))
    if bad.size:
        raise InvalidInput(str(path), f"point {bad[0]} has a non-finite coordinate")
    return points, ids


def _all_numbers(line: str) -> bool:
    try:
        [float(c) for c in line.split(",")]
    except ValueError:
        return False
    return True


def _read_csv(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """``x,y,z[,id]`` rows, an optional header line, ``#`` comments. NumPy's reader parses a well-formed file in
    chunks (peak memory near the array's own); a file it refuses is read again line by line for a message that
    names the line."""
    try:
        with open(path, encoding="utf-8") as fh:
            first = fh.readline()
        header = bool(first) and not _all_numbers(first.rstrip("\r\n"))
        table = np.loadtxt(path, delimiter=",", comments="#", skiprows=1 if header else 0, ndmin=2,
                           dtype=np.float64, encoding="utf-8")  # fmt: skip
    except UnicodeDecodeError:
        raise InvalidInput(str(path), "not a text file") from None
    except ValueError:
        table = None
    if table is not None and table.shape[0] and table.shape[1] in (3, 4) and np.all(np.isfinite(table)):
        return _csv_columns(path, table)
    return _read_csv_lines(path)


def _csv_columns(path: Path, table: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """The points (and ids, from a fourth column of integers) of a CSV table ``(L, 3 or 4) float64``."""
    ids = None
    if table.shape[1] == 4:
        if np.any(table[:, 3] != np.round(table[:, 3])):
            raise InvalidInput(str(path), "the id column must hold integers")
        ids = table[:, 3].astype(np.int64)
    return np.ascontiguousarray(table[:, :3]), ids


def _read_csv_lines(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`_read_csv` line by line: the message of a refused file names its line."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise InvalidInput(str(path), "not a text file") from None
    rows, ncols, start = [], None, 0
    if lines and not _all_numbers(lines[0]):
        start = 1  # a header line (a first row in scientific notation, 1e-01, is data)
    for lineno, line in enumerate(lines[start:], start=start + 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cells = [c.strip() for c in line.split(",")]
        if len(cells) not in (3, 4):
            raise InvalidInput(f"{path}:{lineno}", f"expected 3 or 4 columns (x,y,z[,id]), got {len(cells)}")
        if ncols is None:
            ncols = len(cells)
        elif len(cells) != ncols:
            raise InvalidInput(f"{path}:{lineno}", f"expected {ncols} columns like the first row, got {len(cells)}")
        try:
            values = [float(c) for c in cells]
        except ValueError:
            raise InvalidInput(f"{path}:{lineno}", f"not a number in {line.strip()!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise InvalidInput(f"{path}:{lineno}", "non-finite coordinate")
        rows.append(values)
    if not rows:
        raise InvalidInput(str(path), "no points")
    return _csv_columns(path, np.array(rows))


def _load_trimesh(path: Path, what: str):
    import trimesh

    try:
        loaded = trimesh.load(str(path), file_type=path.suffix.lower().lstrip("."), process=False)
    except Exception as exc:  # trimesh raises many kinds on malformed files
        raise InvalidInput(str(path), f"not a readable {what} file ({type(exc).__name__}: {exc})") from None
    return loaded


#: Share of a float32 mesh's faces whose loss to rounding is only warned about; above it ingest refuses.
MAX_PRECISION_LOSS = 0.5


def _gltf_extensions(path: Path) -> set[str]:
    """The extensions a glTF file (``.gltf`` JSON or ``.glb`` binary) declares it uses; empty when unreadable."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(20)
            if head[:4] == b"glTF" and len(head) == 20:
                length, kind = struct.unpack("<II", head[12:20])
                if kind != 0x4E4F534A:  # "JSON"
                    return set()
                doc = json.loads(fh.read(length).decode("utf-8"))
            else:
                doc = json.loads((head + fh.read()).decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, struct.error):
        return set()
    if not isinstance(doc, dict):
        return set()
    names = [*doc.get("extensionsUsed", []), *doc.get("extensionsRequired", [])]
    return {name for name in names if isinstance(name, str)}


def precision_note(path: Path, vertices: np.ndarray, faces: np.ndarray) -> str | None:
    """A note when a mesh stored in float32 loses faces to its precision (they round to slivers far from the
    origin); InvalidInput when it loses most of them. None when the file holds float64 values or loses nothing.

    vertices : (V, 3) float64 as read; faces : (F, 3) int
    """
    used = np.unique(np.asarray(faces).ravel())
    v = vertices[used]
    if v.size == 0 or not np.all(np.isfinite(v)) or not np.array_equal(v.astype(np.float32).astype(np.float64), v):
        return None  # not float32 values (or not checkable here: clean_mesh reports it)
    try:
        kept = Scene(vertices, faces).n_faces
    except InvalidInput:
        kept = 0
    lost = int(len(faces)) - kept
    if lost == 0:
        return None
    magnitude = float(np.abs(v).max())
    spacing = float(np.spacing(np.float32(magnitude)))
    share = lost / max(1, len(faces))
    # Only a loss that float32's spacing at this distance from the origin explains is blamed on precision.
    edges = np.linalg.norm(vertices[faces[:, 1]] - vertices[faces[:, 0]], axis=1)
    if spacing < 1e-3 * float(np.median(edges[edges > 0])) if np.any(edges > 0) else True:
        return None
    message = (f"the file stores float32 coordinates up to {magnitude:.3g} from its origin (a spacing of "
               f"{spacing:.2g}): {lost} of {len(faces)} faces ({100 * share:.1f}%) round to slivers and are lost; "
               "store it in float64 or nearer its origin")  # fmt: skip
    if share > MAX_PRECISION_LOSS:
        raise InvalidInput(str(path), message)
    return f"{path}: {message}"


def check_gltf_uris(path: Path) -> None:
    """Refuse a glTF whose buffers or images point outside its own folder (``../``, absolute paths, URLs):
    a mesh upload must never make the server read another file."""
    from urllib.parse import unquote, urlparse

    from lidia_core.jsonio import loads

    document = loads(path.read_bytes(), str(path))
    if not isinstance(document, dict):
        raise InvalidInput(str(path), "a glTF file is a JSON object")
    folder = path.parent.resolve()
    for kind in ("buffers", "images"):
        entries = document.get(kind) or []
        for i, entry in enumerate(entries if isinstance(entries, list) else []):
            uri = entry.get("uri") if isinstance(entry, dict) else None
            if not isinstance(uri, str) or uri.startswith("data:"):
                continue
            parsed = urlparse(uri)
            target = (folder / unquote(parsed.path)).resolve()
            if parsed.scheme or parsed.netloc or uri.startswith("/") or not target.is_relative_to(folder):
                raise InvalidInput(f"{path}: {kind}[{i}].uri", "must name a file in the glTF's own folder")


def read_mesh(path: str | os.PathLike, max_file_bytes: int = MAX_FILE_BYTES, max_faces: int | None = None):
    """A triangle mesh from any format trimesh reads; multi-part scenes are flattened with their transforms.
    ``max_faces`` is checked from the header (PLY, binary STL, OFF) or the lines (OBJ, ASCII STL) first, and
    on the loaded mesh again. glTF buffers must lie in the file's own folder.

    Refused (InvalidInput naming the file): a Draco-compressed glTF (trimesh cannot decode it), non-finite
    coordinates of vertices a face uses, and a float32 file whose precision loses most of the faces
    (:func:`precision_note`; a smaller loss is a note in ``mesh.metadata["lidia_notes"]``, which ingest reports).
    Vertices no face uses are left for :class:`Scene` to drop, whatever their values.

    returns : ``trimesh.Trimesh`` (not yet cleaned of degenerate faces: :class:`Scene` does that)
    """
    import trimesh

    path = check_file(path, max_file_bytes, "mesh")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InvalidInput(str(path), f"unsupported mesh type {path.suffix!r} (use {', '.join(MESH_SUFFIXES)})")
    if path.suffix.lower() in (".glb", ".gltf") and "KHR_draco_mesh_compression" in _gltf_extensions(path):
        raise InvalidInput(
            str(path),
            "its geometry is Draco-compressed (KHR_draco_mesh_compression), which trimesh cannot decode: "
            "decode it first (the DracoPy package reads Draco; or export the glTF again without compression)",
        )
    bound = mesh_face_bound(path)
    if bound is not None:
        check_count(bound, max_faces, "mesh faces", str(path))
    if path.suffix.lower() == ".gltf":
        check_gltf_uris(path)
    loaded = _load_trimesh(path, "mesh")
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        loaded = trimesh.util.concatenate(meshes) if meshes else None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InvalidInput(str(path), "contains no triangles")
    check_count(len(loaded.faces), max_faces, "mesh faces", str(path))
    used = np.unique(np.asarray(loaded.faces).ravel())
    if used.size and (used.max() >= len(loaded.vertices) or not np.all(np.isfinite(loaded.vertices[used]))):
        raise InvalidInput(str(path), "has non-finite coordinates in vertices its faces use")
    note = precision_note(path, np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces))
    if note is not None:
        loaded.metadata.setdefault("lidia_notes", []).append(note)
    return loaded


# ----------------------------------------------------------------------------------------------------------------
# Putting a map together
# ----------------------------------------------------------------------------------------------------------------
def consistency(points: np.ndarray, mesh, delta: float, stop=None) -> tuple[dict, np.ndarray]:
    """How well the landmarks sit on the mesh, and the nearest face's normal at each landmark.

    points  : (L, 3) float64; mesh : trimesh.Trimesh (map frame, metres); delta : metres
    returns : figures {delta_m, share_within_delta, median_distance_m, ...}, normals (L, 3) float64 unit
    """
    import trimesh

    # In chunks: trimesh's closest_point holds about 9 KB per query point at once (1.8 GB for 200,000).
    distance = np.empty(points.shape[0])
    triangle = np.empty(points.shape[0], dtype=np.int64)
    for a in range(0, points.shape[0], CLOSEST_POINT_CHUNK):
        if stop is not None:
            stop()
        _, distance[a : a + CLOSEST_POINT_CHUNK], triangle[a : a + CLOSEST_POINT_CHUNK] = (
            trimesh.proximity.closest_point(mesh, points[a : a + CLOSEST_POINT_CHUNK])
        )
    # The normals by our own cross product: trimesh zeroes those of faces under an absolute area of 1e-13 m²,
    # which a small (but valid) mesh has, and a zero normal is refused by the graded model.
    corners = np.asarray(mesh.vertices)[np.asarray(mesh.faces)[triangle]]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    figures = {
        "delta_m": float(delta),
        "share_within_delta": float(np.mean(distance <= delta)),
        "median_distance_m": float(np.median(distance)),
        "p90_distance_m": float(np.quantile(distance, 0.9)),
        "landmarks_bbox": np.stack([points.min(axis=0), points.max(axis=0)]).tolist(),
        "mesh_bbox": np.asarray(mesh.bounds).tolist(),
    }
    return figures, normals


def _check_coordinates(points: np.ndarray, what: str) -> None:
    """Refuse coordinates beyond ±MAX_MAP_COORDINATE metres (after scale and transform)."""
    far = np.flatnonzero(np.any(np.abs(points) > MAX_MAP_COORDINATE, axis=1))
    if far.size:
        raise InvalidInput(what, f"point {far[0]} lies beyond ±{MAX_MAP_COORDINATE:g} m (after scale); "
                           "coordinates that far overflow the information sums")  # fmt: skip


def build_bundle(
    points: np.ndarray,
    ids: np.ndarray | None,
    camera: Camera,
    mesh,
    options: IngestOptions,
    sources: dict,
    notes: list[str] | None = None,
    progress=None,
) -> MapBundle:
    """Apply transform and scale, check map/mesh consistency, and assemble what the store keeps.

    points : (L, 3) float64 in the map's units; mesh : trimesh.Trimesh in the mesh's own frame, or None
    progress : optional ``progress(stage, i, n)``, told when the consistency check starts and ends
    """
    import trimesh

    report = progress or (lambda stage, i, n: None)

    notes = list(notes or [])
    if mesh is not None:
        notes += list(getattr(mesh, "metadata", {}).get("lidia_notes", []))
    points = np.asarray(points, dtype=np.float64) * options.scale
    _check_coordinates(points, "landmarks")
    landmarks = LandmarkMap(points, ids, options.sigma)
    scene = normals = None
    figures: dict = {"landmarks_bbox": np.stack([points.min(axis=0), points.max(axis=0)]).tolist()}
    if mesh is not None:
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        if options.transform is not None:
            vertices = vertices @ options.transform[:3, :3].T + options.transform[:3, 3]
        vertices = vertices * options.scale
        _check_coordinates(vertices, "mesh")
        scene = Scene(vertices, np.asarray(mesh.faces))
        n_dropped = scene.n_degenerate_dropped
        if n_dropped:
            notes.append(f"dropped {n_dropped} degenerate mesh faces")
        n_unused = int(vertices.shape[0]) - int(scene.vertices.shape[0])
        if n_unused:
            notes.append(f"dropped {n_unused} mesh vertices no remaining face uses")
        clean = trimesh.Trimesh(scene.vertices, scene.faces, process=False)
        delta = options.consistency_delta or CONSISTENCY_DELTA_REL * scene.diameter
        report("consistency check and normals", 0, 1)
        figures, normals = consistency(landmarks.points, clean, delta, options.stop)
        report("consistency check and normals", 1, 1)
        eps = options.surface_epsilon
        if eps is None:
            eps = min(delta, max(scene.surface_epsilon, 2.0 * figures["p90_distance_m"]))
        scene = Scene(scene.vertices, scene.faces, eps)
        figures["surface_epsilon_m"] = eps
        figures["degenerate_faces_dropped"] = n_dropped
        if figures["share_within_delta"] < LOW_CONSISTENCY_SHARE:
            notes.append(
                f"only {100 * figures['share_within_delta']:.1f}% of landmarks lie within {delta:.3g} m of the mesh: "
                "map and mesh look misaligned (check --scale and --transform)"
            )
    else:
        notes.append("no mesh: occlusion and cast shadows cannot be modelled for this map")
    for note in notes:
        warnings.warn(note, IngestWarning, stacklevel=2)
    info = {
        "sources": sources,
        "options": {
            "scale": options.scale,
            "transform": options.transform.tolist() if options.transform is not None else None,
            "min_track_length": options.min_track_length,
            "max_reprojection_error": None
            if math.isinf(options.max_reprojection_error)
            else options.max_reprojection_error,
        },
        "consistency": figures,
        "notes": notes,
    }
    return MapBundle(landmarks=landmarks, camera=camera, scene=scene, normals=normals, info=info)


def _source(path: Path) -> dict:
    from lidia_core.store import sha256_of

    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file())
        return {"path": str(path), "files": {p.name: sha256_of(p) for p in files}}
    return {"path": str(path), "sha256": sha256_of(path)}


def ingest_colmap(
    model_dir: str | os.PathLike,
    *,
    mesh_path: str | os.PathLike | None = None,
    camera: Camera | None = None,
    camera_id: int | None = None,
    options: IngestOptions = IngestOptions(),
    progress=None,
) -> MapBundle:
    """A map from a COLMAP model: its points3D (filtered) and one of its cameras, or ``camera``.

    ``progress(stage, i, n)``, if given, is told when each stage (reading, the mesh, the check) starts and ends.
    """
    report = progress or (lambda stage, i, n: None)
    report("reading the COLMAP model", 0, 1)
    model = read_colmap(model_dir, options.max_file_bytes, options.max_landmarks)
    report("reading the COLMAP model", 1, 1)
    notes = []
    keep = (model.track_lengths >= options.min_track_length) & (model.errors <= options.max_reprojection_error)
    if not keep.any():
        raise InvalidInput(
            "filters", f"no point of {model.n_points_total} passes --min-track-length / --max-reprojection-error"
        )
    if not keep.all():
        notes.append(
            f"kept {int(keep.sum())} of {model.n_points_total} points after the track-length and error filters"
        )
    if camera is None:
        if camera_id is None:
            if len(model.cameras) != 1:
                raise InvalidInput("camera_id", f"the model has {len(model.cameras)} cameras: choose one with its id")
            camera_id = next(iter(model.cameras))
        if camera_id not in model.cameras:
            raise InvalidInput("camera_id", f"no camera {camera_id} in the model (have {sorted(model.cameras)})")
        camera, cam_notes = camera_from_colmap(model.cameras[camera_id])
        notes += cam_notes
    elif camera_id is not None:
        raise InvalidInput("camera", "give either a camera id or a camera file, not both")
    mesh = _read_mesh_reported(mesh_path, options, report)
    sources = {"kind": "colmap", "landmarks": _source(Path(model_dir)), "camera_id": camera_id,
               "mesh": _source(Path(mesh_path)) if mesh_path is not None else None}  # fmt: skip
    return build_bundle(model.points[keep], model.ids[keep], camera, mesh, options, sources, notes, progress)


def _read_mesh_reported(mesh_path, options: IngestOptions, report):
    if mesh_path is None:
        return None
    report("reading the mesh", 0, 1)
    mesh = read_mesh(mesh_path, options.max_file_bytes, options.max_faces)
    report("reading the mesh", 1, 1)
    return mesh


def ingest_points(
    points_path: str | os.PathLike,
    *,
    camera: Camera,
    mesh_path: str | os.PathLike | None = None,
    options: IngestOptions = IngestOptions(),
    progress=None,
) -> MapBundle:
    """A map from a point file (PLY, NPY, CSV) and a camera (``progress`` as in :func:`ingest_colmap`)."""
    report = progress or (lambda stage, i, n: None)
    report("reading the landmarks", 0, 1)
    points, ids = read_points(points_path, options.max_file_bytes, options.max_landmarks)
    report("reading the landmarks", 1, 1)
    mesh = _read_mesh_reported(mesh_path, options, report)
    sources = {"kind": "points", "landmarks": _source(Path(points_path)),
               "mesh": _source(Path(mesh_path)) if mesh_path is not None else None}  # fmt: skip
    return build_bundle(points, ids, camera, mesh, options, sources, progress=progress)
