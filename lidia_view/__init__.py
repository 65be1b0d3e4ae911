"""The 3D view of a map (the ``view`` extra, viser): :mod:`lidia_view.model` computes what is shown from the core and
the service's engine, :mod:`lidia_view.app` is the viser scene and GUI, :mod:`lidia_view.run` serves it from the CLI.

Layers: it uses ``lidia_core`` and ``lidia_service``; neither imports it, and it imports nothing of the CLI.
"""
