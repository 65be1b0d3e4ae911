# LIDIA service image: the REST API and the zenoh queryables in one process (`lidia serve`).
#
# The build context is the repository root:
#     docker build -f docker/Dockerfile -t lidia .
# The repository's .dockerignore sends only the files named by COPY below (no virtual environment, no .git).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# embreex, pycolmap and rtree are manylinux wheels that bundle their libraries, so no compilers are needed;
# libgomp1 is the system OpenMP runtime, kept as a safety net for the native wheels.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/lidia
COPY pyproject.toml README.md constraints.txt ./
COPY lidia_core/ lidia_core/
COPY service/ service/
COPY cli/ cli/
COPY lidia_cluster/ lidia_cluster/
COPY lidia_view/ lidia_view/
# The exact versions CI tests (constraints.txt); no extras: the service needs neither OpenCV nor matplotlib.
RUN pip install --no-cache-dir -c constraints.txt . && rm -rf build lidia.egg-info

# An unprivileged user owns the map store; the store directory is created (and chowned) before VOLUME so that a
# fresh named volume starts out owned by that user.
RUN groupadd --gid 10001 lidia \
    && useradd --uid 10001 --gid 10001 --create-home --home-dir /home/lidia --shell /usr/sbin/nologin lidia \
    && mkdir -p /data/store \
    && chown -R 10001:10001 /data

# The scoring kernels are compiled here, once, not at each new container's start (about 20 s on 2 cores; the two
# visibility modes' in two processes at once, as numba's compiler holds the interpreter): numba caches them in
# NUMBA_CACHE_DIR, owned by the service's user because numba uses a cache directory only where it may write. The
# cache is specific to the CPU it was compiled on; on another CPU model the server compiles at its first start.
ENV NUMBA_CACHE_DIR=/opt/lidia/numba-cache
RUN mkdir -p "$NUMBA_CACHE_DIR" \
    && { python -c "from lidia_core.warmup import compile_kernels; compile_kernels(('exact',))" & exact=$!; } \
    && python -c "from lidia_core.warmup import compile_kernels; compile_kernels(('fast',))" \
    && wait "$exact" \
    && chown -R 10001:10001 "$NUMBA_CACHE_DIR"

# Every setting is a LIDIA_* variable (service/settings.py). Inside a container the server listens on all interfaces,
# so `lidia serve` needs LIDIA_API_TOKEN (docker run -e LIDIA_API_TOKEN=...; compose reads docker/lidia.env).
ENV LIDIA_STORE=/data/store \
    LIDIA_HOST=0.0.0.0 \
    LIDIA_PORT=8000
VOLUME /data/store

USER 10001:10001
WORKDIR /home/lidia

# 8000: HTTP (REST API); 7447: zenoh over TCP (when the service listens, e.g. LIDIA_ZENOH_LISTEN='["tcp/0.0.0.0:7447"]').
EXPOSE 8000 7447

# No curl in the slim image: probe GET /healthz with the standard library, on the port the server uses.
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('LIDIA_PORT', '8000') + '/healthz', timeout=3)"]

ENTRYPOINT ["lidia"]
CMD ["serve"]
