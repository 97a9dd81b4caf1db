# One image for the router and the three bdcouple processes (`bdcouple router|interface|dem|cnem`).
# Built from the repository root (`.dockerignore` there keeps .venv, runs and caches out of the context).
FROM python:3.11-slim
WORKDIR /opt/bdcouple
COPY pyproject.toml README.md ./
COPY common ./common
COPY dem_solver ./dem_solver
COPY cnem_solver ./cnem_solver
COPY interface_server ./interface_server
RUN pip install --no-cache-dir . && mkdir -p /cache /runs /scenes
# the packings and calibrations (BDCOUPLE_CACHE) and numba's compiled kernels (NUMBA_CACHE_DIR) go to
# the `cache` volume the compose file mounts at /cache, so that they are made once, not on every run
ENV BDCOUPLE_CACHE=/cache/bdcouple NUMBA_CACHE_DIR=/cache/numba PYTHONUNBUFFERED=1
ENTRYPOINT ["bdcouple"]
