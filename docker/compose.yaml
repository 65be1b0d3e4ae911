# LIDIA with a zenoh router and two service replicas on one map store. From the repository root, with a token of
# your own in docker/lidia.env:
#     cp docker/lidia.env.example docker/lidia.env   # then set LIDIA_API_TOKEN in it
#     docker compose -f docker/compose.yaml up --build
# The service listens on every interface of the container, so creating and deleting maps needs the token
# (compose refuses to start without docker/lidia.env; `lidia serve` refuses 0.0.0.0 without a token).
# Robots reach the router at tcp/<docker-host>:7447 and the REST API at http://<docker-host>:8000 (replica 1)
# or :8001 (replica 2). Both replicas declare the same complete queryables: zenoh routes each query to one of them.
name: lidia

x-lidia: &lidia
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: lidia:latest
  depends_on:
    - zenohd
  # A zenoh client exits if the router is not up yet: restart until it is.
  restart: on-failure
  environment: &lidia-environment
    LIDIA_HOST: "0.0.0.0"
    LIDIA_PORT: "8000"
    LIDIA_STORE: /data/store
    LIDIA_DEMO: "true"
    LIDIA_ZENOH_MODE: client
    LIDIA_ZENOH_CONNECT: '["tcp/zenohd:7447"]'
    LIDIA_INSTANCE: lidia_1
  volumes:
    - lidia-store:/data/store
  env_file:
    - path: lidia.env
      required: true
  command: ["serve"]

services:
  zenohd:
    # The zenoh router, at the same version as the Python eclipse-zenoh in constraints.txt.
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    ports:
      - "7447:7447/tcp"

  lidia:
    <<: *lidia
    ports:
      - "8000:8000"

  # A second replica: the same image and settings on the same store volume; its own name in the liveliness token.
  lidia-replica:
    <<: *lidia
    ports:
      - "8001:8000"
    environment:
      <<: *lidia-environment
      LIDIA_INSTANCE: lidia_2

volumes:
  lidia-store:
