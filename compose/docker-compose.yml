# A bdcouple run in containers: a Zenoh router and the three processes, one image.
# The processes are clients of the router (--mode client), which routes between them, so each
# service may run on another host: they only need to reach the router's port 7447. Every link is
# TLS with mutual authentication and a password per process, from a `bdcouple certs` folder:
#
#   bdcouple certs compose/certs            # once (add --host router=<its address> for other hosts)
#   RUN_ID=beam1 SCENE=chain1d-step docker compose -f compose/docker-compose.yml up --build \
#       --abort-on-container-exit --exit-code-from interface
#
# returns the interface's exit code (0: the run ended well) and stops the router. Results land in
# ./runs/$RUN_ID on the host (one HDF5 file per process); packings and numba's kernels are kept in
# the `cache` volume between runs. Three hosts: compose/README.md.
x-bdcouple: &bdcouple
  image: bdcouple:latest
  build:
    context: ..
    dockerfile: compose/Dockerfile
  init: true  # signals reach the process (docker stop: a clean stop, files closed)

x-process: &process
  <<: *bdcouple
  depends_on: [router]
  volumes:
    - ${RUNS_DIR:-../runs}:/runs
    - ./scenes:/scenes:ro
    - ${CERTS_DIR:-./certs}:/certs:ro
    - cache:/cache

# a solver that ended well keeps its container SOLVER_LINGER s more, so that the interface's exit
# (it leaves after the solvers), not the solver's, ends `up --abort-on-container-exit`; a solver that
# failed exits at once with its code, and that ends the run
x-solver: &solver
  <<: *process
  entrypoint: ["/bin/sh", "-c", "bdcouple \"$$@\" || exit $$?; sleep ${SOLVER_LINGER:-10}", "bdcouple"]
  environment:
    TINI_KILL_PROCESS_GROUP: "1"  # docker stop: the signal to bdcouple too, not only to its shell

services:
  router:
    <<: *bdcouple
    command: ["router", "--config", "/etc/bdcouple/router.json5", "--tls", "/certs", "--tls-mutual"]
    volumes:
      - ./router.json5:/etc/bdcouple/router.json5:ro
      - ${CERTS_DIR:-./certs}:/certs:ro
    ports: ["7447:7447"]

  interface:
    <<: *process
    command: ["interface", "--scene", "${SCENE:-chain1d-step}", "--run-id", "${RUN_ID:-compose}",
              "--out", "/runs/${RUN_ID:-compose}", "--mode", "client", "--connect", "${ROUTER:-tls/router:7447}",
              "--tls", "/certs", "--tls-mutual"]

  dem:
    <<: *solver
    command: ["dem", "--scene", "${SCENE:-chain1d-step}", "--run-id", "${RUN_ID:-compose}",
              "--out", "/runs/${RUN_ID:-compose}", "--mode", "client", "--connect", "${ROUTER:-tls/router:7447}",
              "--tls", "/certs", "--tls-mutual"]

  cnem:
    <<: *solver
    command: ["cnem", "--scene", "${SCENE:-chain1d-step}", "--run-id", "${RUN_ID:-compose}",
              "--out", "/runs/${RUN_ID:-compose}", "--mode", "client", "--connect", "${ROUTER:-tls/router:7447}",
              "--tls", "/certs", "--tls-mutual"]

volumes:
  cache:
