"""The ``lidia`` command line."""
