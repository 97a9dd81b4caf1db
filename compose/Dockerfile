# One image for the three bdcouple processes.
FROM python:3.11-slim
WORKDIR /opt/bdcouple
COPY pyproject.toml README.md ./
COPY common ./common
COPY dem_solver ./dem_solver
COPY cnem_solver ./cnem_solver
COPY interface_server ./interface_server
RUN pip install --no-cache-dir .
ENTRYPOINT ["bdcouple"]
