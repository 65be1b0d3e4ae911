"""The durable map store: one directory per map, a JSON manifest and compact binary arrays.

Layout under the store root::

    maps/<name>/manifest.json         format version, sources, counts, units, checksums, consistency, camera
    maps/<name>/landmarks.npy         (L, 3) <f8  world frame, metres
    maps/<name>/landmark_ids.npy      (L,)   <i8
    maps/<name>/mesh_vertices.npy     (V, 3) <f8  (only with a mesh)
    maps/<name>/mesh_faces.npy        (F, 3) <i4 or <i8
    maps/<name>/landmark_normals.npy  (L, 3) <f8  (only with a mesh)
    .staging/                         maps being written; .trash/: maps being replaced or removed
    .uploads/                         files of uploads being ingested (the service)
    .locks/<writer>.lock              one per process writing to the store, locked (flock) while it lives
    .journal/<name>.json              a replace in progress where the kernel cannot swap two directories

A map is written completely under ``.staging`` (files fsynced), then renamed into ``maps/`` in one step, so no
reader ever sees half a map. Names are slugs ``[a-z0-9][a-z0-9_-]{0,63}``; anything else is refused before it
reaches the filesystem. ``demo`` is reserved for the built-in demo map.

The store heals after a crash. Every folder under ``.staging``, ``.trash`` and ``.uploads`` is named after its
writer (``<writer>~...``); :meth:`MapStore.heal` (run when the service starts) removes those whose writer no
longer holds its lock. A replace where ``renameat2(RENAME_EXCHANGE)`` is missing (NFS) is two renames: a
journal written before them names the old map's trash folder and the new map's staging folder, and whoever finds
the journal of a dead writer (``heal`` at start, ``load`` of a missing map) rolls it forward (the new map, written
completely before the journal) or back (the old one), so a reader sees one of them, never neither.
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import re
import shutil
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from lidia_core.errors import BuiltinMap, InvalidInput, MapCorrupt, MapExists, MapNotFound
from lidia_core.geometry import Camera, frozen
from lidia_core.headers import NPY_LOCK
from lidia_core.landmarks import LandmarkMap
from lidia_core.raycast import Scene

FORMAT = "lidia.map"
FORMAT_VERSION = 1
SLUG = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}\Z")
RESERVED_NAMES = frozenset({"demo"})

_ARRAY_FILES = ("landmarks.npy", "landmark_ids.npy", "mesh_vertices.npy", "mesh_faces.npy", "landmark_normals.npy")


def check_name(name: str) -> str:
    """Return ``name`` if it is a valid map name (a slug), else raise InvalidInput."""
    if not isinstance(name, str) or not SLUG.match(name):
        raise InvalidInput("name", f"map names match [a-z0-9][a-z0-9_-]{{0,63}}; got {name!r}")
    return name


@dataclass(frozen=True, eq=False)
class MapBundle:
    """Everything a map holds, ready to be stored: what ingest produces.

    normals : (L, 3) float64 unit surface normals at the landmarks (nearest mesh face), or None without a mesh
    info    : manifest entries describing where it came from (sources, options, consistency figures)
    """

    landmarks: LandmarkMap
    camera: Camera
    scene: Scene | None
    normals: np.ndarray | None
    info: dict


@dataclass(frozen=True, eq=False)
class StoredMap:
    """A map read back from the store."""

    name: str
    landmarks: LandmarkMap
    camera: Camera
    scene: Scene | None
    normals: np.ndarray | None
    manifest: dict

    def __post_init__(self) -> None:
        # Read-only, so that scoring may keep what it derives from them with the map (keyed by the array).
        if self.normals is not None and self.normals.flags.writeable:
            object.__setattr__(self, "normals", frozen(np.asarray(self.normals, dtype=np.float64)))

    @property
    def checksum(self) -> str:
        return self.manifest["map_checksum"]


@dataclass(frozen=True)
class MapEntry:
    """One line of a store listing: a readable manifest, or the reason it cannot be read."""

    name: str
    manifest: dict | None
    error: str | None


def _expected_shapes(manifest: dict) -> dict[str, tuple[int, ...]]:
    c = manifest.get("counts") or {}
    shapes = {"landmarks.npy": (c.get("landmarks"), 3), "landmark_ids.npy": (c.get("landmarks"),)}
    if manifest.get("has_mesh"):
        shapes.update({"mesh_vertices.npy": (c.get("mesh_vertices"), 3), "mesh_faces.npy": (c.get("mesh_faces"), 3)})
    if manifest.get("has_normals"):
        shapes["landmark_normals.npy"] = (c.get("landmarks"), 3)
    return shapes


def check_files(path: Path, name: str, manifest: dict) -> None:
    """Every array file the manifest promises is there, with its counts' shape and its full size (MapCorrupt).

    Cheap (a few bytes of each file's header, no checksum): what ``list`` runs; ``load`` verifies the checksums.
    """
    for filename, shape in _expected_shapes(manifest).items():
        file = path / filename
        try:
            with open(file, "rb") as fh, NPY_LOCK:
                version = np.lib.format.read_magic(fh)
                if version == (1, 0):
                    stored_shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                else:
                    stored_shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
                header = fh.tell()
            size = file.stat().st_size
        except FileNotFoundError:
            raise MapCorrupt(f"map {name!r}: {filename} is missing") from None
        except (OSError, ValueError) as exc:
            raise MapCorrupt(f"map {name!r}: {filename} is unreadable ({exc})") from None
        if tuple(stored_shape) != tuple(shape):
            raise MapCorrupt(f"map {name!r}: {filename} holds {tuple(stored_shape)}, the manifest says {tuple(shape)}")
        expected = header + int(np.prod(stored_shape)) * np.dtype(dtype).itemsize
        if size != expected:
            raise MapCorrupt(f"map {name!r}: {filename} is {size} bytes, {expected} expected (truncated or padded)")


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def finite_json(value):
    """``value`` with every non-finite float replaced by None (JSON has no NaN or infinity)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    return value


def _write_json(path: Path, document) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(document, fh, indent=2, sort_keys=True, allow_nan=False)
        fh.flush()
        os.fsync(fh.fileno())


def _lock_held(lock_path: Path) -> bool:
    """Whether some live writer holds ``lock_path`` (an flock that cannot be taken now)."""
    import fcntl

    try:
        fd = os.open(lock_path, os.O_RDWR)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return True
        raise
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


#: Tests set this to force the two-rename replace (as on NFS, where renameat2 has no RENAME_EXCHANGE).
FORCE_RENAME_FALLBACK = False


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two directories (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    if FORCE_RENAME_FALLBACK:
        return False
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    result = renameat2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE)
    return result == 0


def _write_array(directory: Path, filename: str, array: np.ndarray) -> None:
    path = directory / filename
    with open(path, "wb") as fh:
        np.save(fh, np.ascontiguousarray(array), allow_pickle=False)
        fh.flush()
        os.fsync(fh.fileno())


#: Called between the two renames of a journalled replace, if set (tests kill the process there).
BETWEEN_RENAMES_HOOK = None


def _between_renames() -> None:
    if BETWEEN_RENAMES_HOOK is not None:
        BETWEEN_RENAMES_HOOK()


class MapStore:
    """Maps on disk under ``root``. Thread-safe; writes are atomic renames."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self._lock = threading.Lock()
        self._writer: str | None = None
        self._writer_fd: int | None = None
        self._writer_lock = threading.Lock()

    # ------------------------------------------------------------------------------------------------------------
    @property
    def writer(self) -> str:
        """This store object's writer id, its lock file created and locked on first use."""
        import fcntl

        with self._writer_lock:
            while self._writer is None:
                (self.root / ".locks").mkdir(parents=True, exist_ok=True)
                writer = f"w{os.getpid()}-{uuid.uuid4().hex[:12]}"
                path = self.root / ".locks" / f"{writer}.lock"
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
                fcntl.flock(fd, fcntl.LOCK_EX)
                try:
                    same = os.stat(path).st_ino == os.fstat(fd).st_ino
                except FileNotFoundError:  # a heal elsewhere removed it before the lock was taken: again
                    same = False
                if not same:
                    os.close(fd)
                    continue
                self._writer, self._writer_fd = writer, fd
            return self._writer

    def close(self) -> None:
        """Give up this writer's lock (its lock file is removed; leftovers become :meth:`heal`'s)."""
        with self._writer_lock:
            if self._writer_fd is not None:
                try:
                    (self.root / ".locks" / f"{self._writer}.lock").unlink(missing_ok=True)
                except OSError:
                    pass
                os.close(self._writer_fd)
                self._writer, self._writer_fd = None, None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # at interpreter exit the modules may be gone already
            pass

    def _writer_alive(self, writer: str) -> bool:
        if writer == self._writer:
            return True
        return _lock_held(self.root / ".locks" / f"{writer}.lock")

    def heal(self) -> dict:
        """Finish or undo what dead writers left: replay journals, then remove their staging, trash and upload
        folders and lock files. Folders of live writers are left alone. Returns what was done, by kind."""
        done = {"journals": 0, "removed": 0}
        journal_dir = self.root / ".journal"
        if journal_dir.is_dir():
            for journal in sorted(journal_dir.glob("*.json")):
                done["journals"] += self._replay(journal)
        for sub in (".staging", ".trash", ".uploads"):
            folder = self.root / sub
            if not folder.is_dir():
                continue
            for entry in folder.iterdir():
                writer = entry.name.split("~", 1)[0] if "~" in entry.name else None
                if writer is not None and self._writer_alive(writer):
                    continue
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry, ignore_errors=True)
                else:
                    entry.unlink(missing_ok=True)
                done["removed"] += 1
        locks = self.root / ".locks"
        if locks.is_dir():
            for lock in locks.glob("*.lock"):
                if not self._writer_alive(lock.stem):
                    lock.unlink(missing_ok=True)
        return done

    def _replay(self, journal: Path) -> int:
        """Roll one journal of a dead writer forward or back; 1 if it was replayed, 0 if its writer lives."""
        try:
            entry = json.loads(journal.read_text(encoding="utf-8"))
            name, writer = check_name(entry["name"]), str(entry["writer"])
            staging, trash = self.root / ".staging" / entry["staging"], self.root / ".trash" / entry["trash"]
        except (OSError, ValueError, KeyError, TypeError, InvalidInput):
            journal.unlink(missing_ok=True)  # unreadable: written half (before its fsync); nothing was renamed
            return 1
        if self._writer_alive(writer):
            return 0
        target = self._path(name)
        with self._lock:
            if not target.exists():
                if staging.is_dir():  # complete before the journal was written: roll forward
                    os.rename(staging, target)
                elif trash.is_dir():  # roll back
                    os.rename(trash, target)
                if self.maps_dir.is_dir():
                    _fsync_dir(self.maps_dir)
            journal.unlink(missing_ok=True)
        shutil.rmtree(trash, ignore_errors=True)
        shutil.rmtree(staging, ignore_errors=True)
        return 1

    def recover(self, name: str, wait_s: float = 2.0) -> bool:
        """For a map that is missing: wait out a live writer's replace, or replay a dead one's journal.
        True when a journal was found (so the map may be there now)."""
        journal = self.root / ".journal" / f"{name}.json"
        deadline = time.monotonic() + wait_s
        found = False
        while journal.exists():
            found = True
            if self._replay(journal) or time.monotonic() > deadline:
                break
            time.sleep(0.01)  # a live writer between its two renames: a few milliseconds
        return found

    @contextmanager
    def upload_folder(self) -> Iterator[Path]:
        """A private folder under ``.uploads`` for the files of one upload, removed afterwards (or by
        :meth:`heal` if this process dies first)."""
        folder = self.root / ".uploads" / f"{self.writer}~{uuid.uuid4().hex}"
        folder.mkdir(parents=True)
        try:
            yield folder
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    @property
    def maps_dir(self) -> Path:
        return self.root / "maps"

    def _path(self, name: str) -> Path:
        return self.maps_dir / check_name(name)

    def readable(self) -> bool:
        """Whether the store root exists (or can be created) and can be listed."""
        try:
            self.maps_dir.mkdir(parents=True, exist_ok=True)
            os.listdir(self.maps_dir)
            return True
        except OSError:
            return False

    # ------------------------------------------------------------------------------------------------------------
    def save(self, name: str, bundle: MapBundle, *, replace: bool = False) -> dict:
        """Write a map atomically; refuse an existing name unless ``replace``. Returns the manifest."""
        check_name(name)
        if name in RESERVED_NAMES:
            raise InvalidInput("name", f"{name!r} is reserved for the built-in demo map")
        for sub in ("maps", ".staging", ".trash"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        target = self._path(name)
        if target.exists() and not replace:
            raise MapExists(f"a map named {name!r} already exists (use replace to overwrite it)")
        staging = self.root / ".staging" / f"{self.writer}~{name}-{uuid.uuid4().hex}"
        staging.mkdir()
        try:
            manifest = self._write(staging, name, bundle)
            with self._lock:
                if target.exists():
                    if not replace:
                        raise MapExists(f"a map named {name!r} already exists (use replace to overwrite it)")
                    # Swap in one step where the kernel can; otherwise two renames (a reader in between sees
                    # no map, never half of one).
                    if not _exchange(staging, target):
                        self._replace_by_journal(name, staging, target)
                else:
                    try:
                        os.rename(staging, target)
                    except OSError as exc:  # another process won the race for this name
                        raise MapExists(f"a map named {name!r} already exists") from exc
                _fsync_dir(self.maps_dir)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        return manifest

    def _replace_by_journal(self, name: str, staging: Path, target: Path) -> None:
        """Two renames, recoverable: the journal names both folders before the first rename."""
        trash = self.root / ".trash" / f"{self.writer}~{name}-{uuid.uuid4().hex}"
        journal_dir = self.root / ".journal"
        journal_dir.mkdir(parents=True, exist_ok=True)
        journal = journal_dir / f"{name}.json"
        tmp = journal_dir / f".{name}.{uuid.uuid4().hex}.tmp"
        _write_json(tmp, {"name": name, "writer": self.writer, "staging": staging.name, "trash": trash.name})
        os.rename(tmp, journal)
        _fsync_dir(journal_dir)
        os.rename(target, trash)
        _between_renames()
        os.rename(staging, target)
        _fsync_dir(self.maps_dir)
        journal.unlink()
        shutil.rmtree(trash, ignore_errors=True)

    def _write(self, directory: Path, name: str, bundle: MapBundle) -> dict:
        lm = bundle.landmarks
        _write_array(directory, "landmarks.npy", lm.points.astype("<f8"))
        _write_array(directory, "landmark_ids.npy", lm.ids.astype("<i8"))
        counts = {"landmarks": len(lm), "mesh_vertices": 0, "mesh_faces": 0}
        if bundle.scene is not None:
            faces = bundle.scene.faces
            dtype = "<i4" if bundle.scene.vertices.shape[0] < 2**31 else "<i8"
            _write_array(directory, "mesh_vertices.npy", bundle.scene.vertices.astype("<f8"))
            _write_array(directory, "mesh_faces.npy", faces.astype(dtype))
            counts.update(mesh_vertices=int(bundle.scene.vertices.shape[0]), mesh_faces=int(faces.shape[0]))
        if bundle.normals is not None:
            _write_array(directory, "landmark_normals.npy", np.asarray(bundle.normals, dtype="<f8"))
        checksums = {f: sha256_of(directory / f) for f in _ARRAY_FILES if (directory / f).exists()}
        from lidia_core import __version__

        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": name,
            "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "lidia_version": __version__,
            "units": {"length": "metre", "angle": "radian"},
            "sigma": lm.sigma,
            "camera": bundle.camera.to_dict(),
            "has_mesh": bundle.scene is not None,
            "has_normals": bundle.normals is not None,
            "surface_epsilon": bundle.scene.surface_epsilon if bundle.scene is not None else None,
            "counts": counts,
            "checksums": checksums,
            "map_checksum": lm.checksum,
            "mesh_checksum": bundle.scene.checksum if bundle.scene is not None else None,
            **bundle.info,
        }
        manifest = finite_json(manifest)  # NaN and infinities become null: the manifest stays valid JSON
        _write_json(directory / "manifest.json", manifest)
        _fsync_dir(directory)
        return manifest

    # ------------------------------------------------------------------------------------------------------------
    def manifest(self, name: str) -> dict:
        """The manifest of a stored map (MapNotFound, MapCorrupt)."""
        path = self._path(name)
        if not path.is_dir() and not (self.recover(name) and path.is_dir()):
            raise MapNotFound(f"no map named {name!r}")
        try:
            with open(path / "manifest.json", encoding="utf-8") as fh:
                manifest = json.load(fh)
        except FileNotFoundError:
            raise MapCorrupt(f"map {name!r}: manifest.json is missing") from None
        except (OSError, ValueError) as exc:
            raise MapCorrupt(f"map {name!r}: manifest.json is unreadable ({exc})") from None
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise MapCorrupt(f"map {name!r}: manifest.json is not a LIDIA map manifest")
        if manifest.get("format_version") != FORMAT_VERSION:
            raise MapCorrupt(f"map {name!r}: format version {manifest.get('format_version')!r} is not supported")
        return manifest

    def load(self, name: str) -> StoredMap:
        """Read a map back, verifying every file's checksum (MapNotFound, MapCorrupt).

        A map replaced while it is being read is read again (its directory changed under the reader).
        """
        path = self._path(name)
        for attempt in range(3):
            try:
                inode = path.stat().st_ino
            except FileNotFoundError:
                if not self.recover(name) or not path.exists():
                    raise MapNotFound(f"no map named {name!r}") from None
                inode = path.stat().st_ino
            try:
                return self._load_once(name, path)
            except (MapCorrupt, MapNotFound):
                try:
                    replaced = path.stat().st_ino != inode
                except FileNotFoundError:
                    replaced = False
                if attempt == 2 or not replaced:
                    raise
        raise AssertionError("unreachable")  # pragma: no cover

    def _load_once(self, name: str, path: Path) -> StoredMap:
        manifest = self.manifest(name)

        def array(filename: str) -> np.ndarray:
            file = path / filename
            try:
                if sha256_of(file) != manifest["checksums"][filename]:
                    raise MapCorrupt(f"map {name!r}: {filename} does not match its checksum")
                with NPY_LOCK:
                    return np.load(file, allow_pickle=False)
            except MapCorrupt:
                raise
            except (OSError, KeyError, ValueError, EOFError) as exc:
                raise MapCorrupt(f"map {name!r}: {filename} is unreadable ({exc})") from None

        try:
            landmarks = LandmarkMap(array("landmarks.npy"), array("landmark_ids.npy"), manifest["sigma"])
            camera = Camera(**manifest["camera"])
            scene = None
            if manifest["has_mesh"]:
                scene = Scene(array("mesh_vertices.npy"), array("mesh_faces.npy"), manifest["surface_epsilon"])
            normals = array("landmark_normals.npy") if manifest.get("has_normals") else None
        except (InvalidInput, KeyError, TypeError) as exc:
            raise MapCorrupt(f"map {name!r}: stored content is invalid ({exc})") from None
        if landmarks.checksum != manifest["map_checksum"]:
            raise MapCorrupt(f"map {name!r}: landmarks do not match the manifest's map checksum")
        return StoredMap(name, landmarks, camera, scene, normals, manifest)

    def list(self) -> list[MapEntry]:
        """Every map directory, sorted by name; an unreadable one is listed with its error, not hidden."""
        if not self.maps_dir.is_dir():
            return []
        entries = []
        for path in sorted(self.maps_dir.iterdir()):
            if not path.is_dir() or not SLUG.match(path.name):
                continue
            try:
                manifest = self.manifest(path.name)
                check_files(path, path.name, manifest)
                entries.append(MapEntry(path.name, manifest, None))
            except MapCorrupt as exc:
                entries.append(MapEntry(path.name, None, str(exc)))
        return entries

    def delete(self, name: str) -> None:
        """Remove a map (MapNotFound if there is none, BuiltinMap for ``demo``)."""
        if name in RESERVED_NAMES:
            raise BuiltinMap(f"{name!r} is the built-in demo map: it cannot be removed")
        path = self._path(name)
        (self.root / ".trash").mkdir(parents=True, exist_ok=True)
        trash = self.root / ".trash" / f"{self.writer}~{name}-{uuid.uuid4().hex}"
        with self._lock:
            try:
                os.rename(path, trash)
            except FileNotFoundError:
                raise MapNotFound(f"no map named {name!r}") from None
        shutil.rmtree(trash, ignore_errors=True)

    def exists(self, name: str) -> bool:
        return self._path(name).is_dir()
