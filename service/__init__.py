"""The LIDIA service: REST and zenoh over one shared engine (see the service issue; not built yet)."""
