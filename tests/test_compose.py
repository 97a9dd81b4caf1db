"""compose/: the file checked against the CLI as far as a machine without a Docker engine allows.

Every service's command is parsed by bdcouple's own argument parser; the endpoints, volumes, image
and caches are checked against compose/router.json5, the Dockerfile and .dockerignore; the solvers'
entry point is run with a stand-in `bdcouple`; `docker compose config` (or Debian's
`docker-compose config`) validates and interpolates the file when one of them is installed.
"""
from __future__ import annotations

import fnmatch
import json
import os
import re
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

from common.cli.main import build_parser  # noqa: E402
from common.errors import TransportError  # noqa: E402
from common.io.scene import builtin_scenes  # noqa: E402
from common.transport.session import router_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "compose"
ROLES = ("interface", "dem", "cnem")
_VAR = re.compile(r"\$\$|\$\{(\w+)(?::-([^}]*))?\}")


def interpolate(value, env: dict[str, str]):
    """Compose's interpolation of ``${VAR:-default}`` and ``$$`` over a loaded file's strings."""
    if isinstance(value, str):
        return _VAR.sub(lambda m: "$" if m.group(0) == "$$" else env.get(m.group(1), m.group(2) or ""), value)
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    return value


@pytest.fixture(scope="module")
def services():
    doc = yaml.safe_load((COMPOSE / "docker-compose.yml").read_text())
    return interpolate(doc, {})["services"], doc


def mounts(service: dict) -> dict[str, tuple[str, bool]]:
    """container path -> (source, read-only) of a service's short-syntax volumes."""
    out = {}
    for v in service.get("volumes", []):
        parts = v.split(":")
        out[parts[1]] = (parts[0], len(parts) > 2 and parts[2] == "ro")
    return out


def dockerfile_env() -> dict[str, str]:
    env = {}
    for line in (COMPOSE / "Dockerfile").read_text().splitlines():
        if line.startswith("ENV "):
            env.update(kv.split("=", 1) for kv in line[4:].split())
    return env


def test_one_image_for_the_router_and_the_three_processes(services):
    svc, _ = services
    assert set(svc) == {"router", *ROLES}
    images = {s["image"] for s in svc.values()}
    builds = {json.dumps(s["build"], sort_keys=True) for s in svc.values()}
    assert len(images) == 1 and len(builds) == 1, (images, builds)
    build = next(iter(svc.values()))["build"]
    assert (COMPOSE / build["context"]).resolve() == ROOT and (ROOT / build["dockerfile"]).is_file()
    assert all(s.get("init") for s in svc.values())  # signals reach bdcouple: a clean stop on `docker stop`


def test_the_processes_are_clients_of_the_router_the_file_configures(services):
    svc, _ = services
    router = build_parser().parse_args(svc["router"]["command"])
    assert router.command == "router" and not router.listen
    source, ro = mounts(svc["router"])[str(router.config)]
    assert ro and (COMPOSE / source).resolve() == COMPOSE / "router.json5"
    with pytest.raises(TransportError, match="need the certificates"):  # the file alone: no plain router
        router_config(str(COMPOSE / "router.json5"))
    conf = router_config(str(COMPOSE / "router.json5"), tls={"tls_ca": "ca.pem", "tls_cert": "c.pem", "tls_key": "c.key"})
    listen = json.loads(conf.get_json("listen/endpoints"))
    assert len(listen) == 1 and listen[0].startswith("tls/0.0.0.0:"), listen
    port = listen[0].rsplit(":", 1)[1]
    assert f"{port}:{port}" in svc["router"]["ports"]  # reachable from the other hosts
    assert router.tls_mutual and mounts(svc["router"])[str(router.tls)][1]  # the certificates, read-only
    for role in ROLES:
        a = build_parser().parse_args(svc[role]["command"])
        assert a.command == role and a.mode == "client" and not a.listen, (role, a)
        assert a.connect == [f"tls/router:{port}"], (role, a.connect)  # the router service's name and port
        assert a.tls == str(router.tls) and a.tls_mutual and mounts(svc[role])[a.tls][1], (role, a)
        assert svc[role]["depends_on"] == ["router"]
        assert a.scene in builtin_scenes() or a.scene.startswith("/scenes/"), a.scene
        m = mounts(svc[role])
        assert m["/scenes"][1] and (COMPOSE / m["/scenes"][0]).resolve() == COMPOSE / "scenes"  # read-only
        assert not m["/runs"][1] and str(a.out).startswith("/runs/")  # results on the host's runs/
    runs = {build_parser().parse_args(svc[r]["command"]).run_id for r in ROLES}
    assert len(runs) == 1  # one run id for the three


def test_the_caches_are_kept_on_a_volume(services):
    svc, doc = services
    env = dockerfile_env()
    for role in ROLES:
        m = mounts(svc[role])
        assert "/cache" in m and m["/cache"][0] in doc["volumes"], m  # a named volume: kept between runs
        for var in ("BDCOUPLE_CACHE", "NUMBA_CACHE_DIR"):
            assert env[var].startswith("/cache/"), (var, env)


def test_the_dockerignore_keeps_the_context_small_and_the_sources_in():
    patterns = [p.strip() for p in (ROOT / ".dockerignore").read_text().splitlines()
                if p.strip() and not p.startswith("#")]

    def ignored(path: str) -> bool:
        return any(fnmatch.fnmatch(path, p) or fnmatch.fnmatch(path, p.replace("**/", "")) or
                   path.startswith(p.rstrip("/") + "/") for p in patterns)

    for heavy in (".venv", ".git", "runs", "studies", "runs/x/dem.h5", "common/__pycache__/x.pyc"):
        assert ignored(heavy), heavy
    copied = [line.split()[1:-1] for line in (COMPOSE / "Dockerfile").read_text().splitlines()
              if line.startswith("COPY ")]
    for src in (s for group in copied for s in group):
        assert (ROOT / src).exists() and not ignored(src), src


def test_a_solver_ending_well_lingers_and_a_failing_one_exits_with_its_code(services, tmp_path):
    """The solvers' entry point: `up --abort-on-container-exit` must end with the interface, which
    leaves after them, so a solver that ended well keeps its container a while; one that failed
    exits at once with its code (and that ends the run)."""
    _, doc = services
    fake = tmp_path / "bdcouple"
    fake.write_text('#!/bin/sh\necho "$@" > "$(dirname "$0")/args"\nexit "$FAKE_CODE"\n')
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    env = {**os.environ, "PATH": f"{tmp_path}:{os.environ['PATH']}"}
    entry = interpolate(doc["services"]["dem"]["entrypoint"], {"SOLVER_LINGER": "0"})
    command = interpolate(doc["services"]["dem"]["command"], {})
    for code in (0, 3):
        out = subprocess.run(entry + command, env={**env, "FAKE_CODE": str(code)}, timeout=30)
        assert out.returncode == code
        assert (tmp_path / "args").read_text().split() == command
    entry = interpolate(doc["services"]["dem"]["entrypoint"], {})
    assert entry[-2].endswith("sleep 10")  # the default linger (the interface leaves within ~0.1 s)


def _compose_cli() -> list[str] | None:
    if shutil.which("docker") and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


def test_docker_compose_config_validates_and_interpolates_the_file():
    cli = _compose_cli()
    if cli is None:
        pytest.skip("neither `docker compose` nor `docker-compose` is installed (Debian: apt install docker-compose)")
    env = {**os.environ, "RUN_ID": "r1", "SCENE": "/scenes/s.toml", "ROUTER": "tls/203.0.113.5:7447"}
    out = subprocess.run(cli + ["-f", str(COMPOSE / "docker-compose.yml"), "config"], capture_output=True,
                         text=True, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    svc = yaml.safe_load(out.stdout)["services"]
    for role in ROLES:
        a = build_parser().parse_args(svc[role]["command"])
        assert (a.run_id, a.scene, str(a.out), a.connect) == ("r1", "/scenes/s.toml", "/runs/r1",
                                                               ["tls/203.0.113.5:7447"])
