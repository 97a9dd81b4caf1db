# Multi-host deployment: a Zenoh router and the three processes of one run.
# Each service may be moved to another host (docker context / swarm / k8s):
# they only need to reach the router's TCP endpoint.
#
#   RUN_ID=beam1 SCENE=chain1d-step docker compose -f compose/docker-compose.yml up --build
#
# Results land in ./runs/$RUN_ID on the host (one HDF5 file per process).
x-bdcouple: &bdcouple
  build:
    context: ..
    dockerfile: compose/Dockerfile
  volumes:
    - ../runs:/runs
    - ./scenes:/scenes:ro
  depends_on: [router]

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--config", "/etc/zenoh/router.json5"]
    volumes:
      - ./router.json5:/etc/zenoh/router.json5:ro
    ports: ["7447:7447"]

  interface:
    <<: *bdcouple
    command: ["interface", "--scene", "${SCENE:-chain1d-step}", "--run-id", "${RUN_ID:-compose}",
              "--out", "/runs/${RUN_ID:-compose}", "--connect", "tcp/router:7447"]

  dem:
    <<: *bdcouple
    command: ["dem", "--scene", "${SCENE:-chain1d-step}", "--run-id", "${RUN_ID:-compose}",
              "--out", "/runs/${RUN_ID:-compose}", "--connect", "tcp/router:7447"]

  cnem:
    <<: *bdcouple
    command: ["cnem", "--scene", "${SCENE:-chain1d-step}", "--run-id", "${RUN_ID:-compose}",
              "--out", "/runs/${RUN_ID:-compose}", "--connect", "tcp/router:7447"]
