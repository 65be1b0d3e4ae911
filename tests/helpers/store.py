"""Maps of the store's tests, and a replace killed between its two renames."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from lidia_core import LandmarkMap
from lidia_core.demo import demo_scene
from lidia_core.store import MapBundle, MapStore

ROOT = Path(__file__).resolve().parents[2]

def bundle(n: int = 200, seed: int = 0, with_mesh: bool = True) -> MapBundle:
    demo = demo_scene(n_landmarks=n, seed=seed)
    ids = np.arange(n, dtype=np.int64) * 3 + 11
    landmarks = LandmarkMap(demo.landmarks.points, ids, sigma=0.002)
    normals = np.tile([0.0, 0.0, 1.0], (n, 1)) if with_mesh else None
    return MapBundle(landmarks, demo.camera, demo.scene if with_mesh else None, normals, {"sources": {"kind": "test"}})


REPLACE_AND_DIE = """
import os, sys
import lidia_core.store as store
from tests.helpers.store import bundle
store.FORCE_RENAME_FALLBACK = True  # as on NFS: no renameat2(RENAME_EXCHANGE)
store.BETWEEN_RENAMES_HOOK = lambda: os.kill(os.getpid(), 9)
store.MapStore(sys.argv[1]).save("craft", bundle(seed=1), replace=True)
"""


def _python(code: str, *args: str, **kwargs):
    return subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          **kwargs)  # fmt: skip


def killed_replace(root: Path) -> dict:
    """Store map 'craft' (seed 0), then replace it (seed 1) in a process killed between the two renames."""
    MapStore(root).save("craft", bundle(seed=0))
    result = _python(REPLACE_AND_DIE, str(root))
    assert result.returncode == -signal.SIGKILL, result.stderr
    assert not (root / "maps" / "craft").exists()  # in neither place: what a reader saw before the journal
    return json.loads((root / ".journal" / "craft.json").read_text())
