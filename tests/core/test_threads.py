"""single_threaded_blas: one BLAS thread while LIDIA works, the previous setting back afterwards."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from threadpoolctl import ThreadpoolController

from lidia_core import best_view
from lidia_core.raycast import blas_single_threaded, single_threaded_blas


def blas_threads() -> list[int]:
    """Threads of NumPy's own BLAS (SciPy may load a second one later, which LIDIA does not call)."""
    numpy_dir = str(Path(np.__file__).parent.parent)
    return [
        lib["num_threads"]
        for lib in ThreadpoolController().info()
        if lib["user_api"] == "blas" and lib["filepath"].startswith(numpy_dir) and "numpy" in lib["filepath"]
    ]


@pytest.fixture
def two_blas_threads():
    import time

    from lidia_core import raycast

    controller = ThreadpoolController()
    if not blas_threads():
        pytest.skip("NumPy reports no BLAS library to limit")
    # The limit is process-wide: wait (bounded) for work that an earlier test left running in a thread of its own
    # (a server's or a view's) to leave its body, so that this test owns the limit.
    deadline = time.monotonic() + 60.0
    while raycast._BLAS_USERS and time.monotonic() < deadline:
        time.sleep(0.05)
    assert raycast._BLAS_USERS == 0, "another thread keeps BLAS limited"
    with controller.limit(limits=2, user_api="blas"):
        yield


def _in_a_process_of_its_own(name: str) -> bool:
    """Run test ``name`` of this module in a fresh interpreter (True: done there) unless this is that interpreter.

    The BLAS limit is process-wide state of OpenBLAS, and in the whole suite other modules (the schemathesis
    ones build an app at import) leave it in states these tests cannot own; alone, they see only their own."""
    if os.environ.get("LIDIA_TEST_ISOLATED") == "1":
        return False
    # Plain pytest, without the plugins (hypothesis, schemathesis, xdist) that take seconds to load.
    result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-o", "addopts=", "-p", "no:cacheprovider",
                             f"{__file__}::{name}"],
                            env={**os.environ, "LIDIA_TEST_ISOLATED": "1", "PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1"},
                            capture_output=True, text=True, timeout=240)  # fmt: skip
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-2000:]
    return True


def test_limit_inside_and_restored_after_nested_and_concurrent_bodies(two_blas_threads):
    if _in_a_process_of_its_own("test_limit_inside_and_restored_after_nested_and_concurrent_bodies"):
        return
    inside, started, release = [], threading.Event(), threading.Event()

    def worker():
        with single_threaded_blas():
            started.set()
            release.wait(5)
            inside.append(set(blas_threads()))

    thread = threading.Thread(target=worker)
    with single_threaded_blas():
        assert set(blas_threads()) == {1}
        thread.start()
        started.wait(5)
        with single_threaded_blas():
            assert set(blas_threads()) == {1}
        release.set()
        thread.join(5)
        # The other thread's body has left; this one still runs: the limit holds.
        assert inside == [{1}] and set(blas_threads()) == {1}
    assert set(blas_threads()) == {2}


def test_best_view_runs_with_one_blas_thread_and_restores(two_blas_threads, monkeypatch):
    if _in_a_process_of_its_own("test_best_view_runs_with_one_blas_thread_and_restores"):
        return
    seen = []
    import lidia_core.viewpoint as viewpoint

    original = viewpoint.fov_mask_relative32  # the sweep's matrix product, one per chunk of orientations

    def spy(*args):
        seen.append(blas_threads())
        return original(*args)

    monkeypatch.setattr(viewpoint, "fov_mask_relative32", spy)
    from lidia_core.demo import demo_scene

    demo = demo_scene(200)
    best_view(demo.landmarks, demo.scene, demo.camera, np.array([12.0, 0.0, 3.0]), n_directions=50)
    assert seen and all(set(s) == {1} for s in seen)
    assert set(blas_threads()) == {2}


def test_decorator_keeps_the_signature_and_the_result():
    @blas_single_threaded
    def f(a, *, b=2):
        """Doc."""
        return a + b

    assert f(1, b=3) == 4 and f.__doc__ == "Doc." and f.__name__ == "f"
    assert np.isfinite(f(1.0))
