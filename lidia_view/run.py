"""Run the 3D view from the command line: ``lidia view`` and ``lidia serve --view``."""

from __future__ import annotations

import sys
import time


def view_engine(store=None):
    """An engine on the store (``None``: the default one) that also serves the built-in ``demo`` map."""
    from lidia_service.engine import Engine
    from lidia_service.settings import Settings

    overrides = {"store": store} if store is not None else {}
    return Engine(Settings(demo=True, zenoh=False, **overrides))


def run_view(engine, map_id: str, *, duration: float = 0.0, **options) -> None:
    """Serve the view of ``map_id`` until interrupted (or for ``duration`` seconds when positive).

    options : as :class:`lidia_view.app.View` takes them (poses, camera_frame, lights, best_view_at, plan, host, port)
    """
    from lidia_view.app import View, require_viser

    require_viser()  # before the map is loaded: say at once what is missing
    view = View(engine, map_id, **options).start()
    print(f"lidia: view of {map_id!r} on {view.url}", file=sys.stderr, flush=True)
    try:
        if duration > 0:
            time.sleep(duration)
        else:
            while True:
                time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        view.stop()
