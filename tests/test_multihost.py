"""Several hosts on one machine: each process in a network namespace of its own, with its own
address from the documentation range 198.51.100.0/24, the namespaces joined by veth pairs to a
bridge (in a namespace of its own too, so that the machine's own network is never touched).

(a) peer to peer: the interface listens, the solvers connect to it; (b) through `bdcouple router`
in a fourth namespace, the three processes its clients. The results of chain1d-step equal those of
`bdcouple run` on loopback, bit for bit. Then a link cut in the middle of a run (`ip link set ...
down`): the interface names the process behind it and every process ends by itself.

Needs root and `ip netns` (skipped with the reason otherwise); the test creates and deletes the
namespaces (unique names per run) and ends the processes it started by their PID.
"""
from __future__ import annotations

import os
import re
import secrets
import shutil
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import h5py
import pytest

from common.cli.launcher import BLAS_THREAD_VARIABLES
from hosts import BDCOUPLE, ROLES, Processes, assert_same_results, launcher_run, write_scene

pytestmark = pytest.mark.integration

SUBNET = "198.51.100"  # RFC 5737 TEST-NET-2: no other address is ever a target
ADDRESSES = {"interface": 11, "dem": 12, "cnem": 13, "router": 14}
PORT = 7447  # every host has its own network stack: the documented port, no clash with the machine's


def _ip(*args: str) -> None:
    out = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if out.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {out.stderr.strip()}")


class Hosts:
    """Four namespaces ("hosts") on one bridge; ``down()`` deletes them all (idempotent)."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 100000}{secrets.token_hex(2)}"
        self.ns = {name: f"bdc{tag}-{name}" for name in ADDRESSES}
        self.hub = f"bdc{tag}-hub"
        self.made: list[str] = []

    def up(self) -> None:
        self._add(self.hub)
        _ip("-n", self.hub, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.hub, "link", "set", "br0", "up")
        for name, host in ADDRESSES.items():
            ns = self.ns[name]
            self._add(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            # the pair is made in the hub with its other end straight in the host: no name in the machine's namespace
            _ip("-n", self.hub, "link", "add", self.port(name), "type", "veth", "peer", "name", "eth0", "netns", ns)
            _ip("-n", self.hub, "link", "set", self.port(name), "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{self.addr(name)}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def _add(self, ns: str) -> None:
        _ip("netns", "add", ns)
        self.made.append(ns)

    def down(self) -> None:
        while self.made:
            ns = self.made.pop()
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)

    @staticmethod
    def port(name: str) -> str:
        return f"v-{name}"

    @staticmethod
    def addr(name: str) -> str:
        return f"{SUBNET}.{ADDRESSES[name]}"

    def cut(self, name: str) -> None:
        """Take the host's link down at the bridge (its cable pulled)."""
        _ip("-n", self.hub, "link", "set", self.port(name), "down")

    def mend(self, name: str) -> None:
        _ip("-n", self.hub, "link", "set", self.port(name), "up")

    def run_in(self, name: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns[name], *argv]


@pytest.fixture(scope="module")
def hosts():
    if os.geteuid() != 0:
        pytest.skip("needs root: network namespaces, veth pairs and a bridge")
    if shutil.which("ip") is None:
        pytest.skip("needs iproute2's `ip` (ip netns)")
    net = Hosts()
    try:
        try:
            net.up()
        except RuntimeError as exc:
            pytest.skip(f"cannot make network namespaces here: {exc}")
        yield net
    finally:
        net.down()
    assert not [ns for ns in net.ns.values() if Path(f"/run/netns/{ns}").exists()]


# chain1d-step as it is; a small coupled 3D beam: the reduced paper beam over 3 us (~530 steps, ~13 s a run)
SCENES = {"chain1d-step": ("chain1d-step", {}), "beam3d": ("paper-beam-reduced", {"time.duration": "3 us"})}


@pytest.fixture(scope="module")
def references(tmp_path_factory):
    """Each scene by `bdcouple run` on loopback (made once), and its scene file."""
    made: dict[str, tuple[Path, Path]] = {}

    def get(key: str) -> tuple[Path, Path]:
        if key not in made:
            folder = tmp_path_factory.mktemp(f"loopback-{key}")
            name, overrides = SCENES[key]
            scene = write_scene(folder, name, "s.toml", overrides)
            launcher_run(scene, folder / "run")
            made[key] = scene, folder / "run"
        return made[key]
    return get


@pytest.fixture
def procs():
    p = Processes()
    yield p
    p.stop()  # whatever is left, by PID


def start_run(hosts: Hosts, procs: Processes, topology: str, scene: Path, out: Path, run_id: str,
              certs: Path | None = None) -> None:
    """The router (topology "router") and the three processes, each in its host, with the BLAS threads
    `bdcouple run` gives its processes (one: the interface's 3D solve sums in another order with two).
    ``certs``: a `bdcouple certs` folder: mutual TLS, and through the router the processes' passwords."""
    env = {**os.environ, **dict.fromkeys(BLAS_THREAD_VARIABLES, "1")}
    scheme = "tls" if certs else "tcp"
    tls = ["--tls", str(certs), "--tls-mutual"] if certs else []
    if topology == "router":
        users = ["--users", str(certs / "users.txt")] if certs else []
        procs.start("router", hosts.run_in("router", BDCOUPLE + ["router", "--listen", f"{scheme}/{hosts.addr('router')}:{PORT}"]
                                           + tls + users), out.parent / f"{run_id}-router.log")
        links = {role: ["--mode", "client", "--connect", f"{scheme}/{hosts.addr('router')}:{PORT}"] + tls
                 + (["--password-file", str(certs / f"{role}.password")] if certs else []) for role in ROLES}
    else:
        links = {"interface": ["--mode", "peer", "--listen", f"{scheme}/{hosts.addr('interface')}:{PORT}"] + tls,
                 **{r: ["--mode", "peer", "--connect", f"{scheme}/{hosts.addr('interface')}:{PORT}"] + tls
                    for r in ("dem", "cnem")}}
    for role in ROLES:
        argv = BDCOUPLE + [role, "--scene", str(scene), "--run-id", run_id, "--out", str(out)] + links[role]
        procs.start(role, hosts.run_in(role, argv), out.parent / f"{run_id}-{role}.log", env=env)


# every case runs by default (issue: (a), (b), (c) of chain1d-step and of a small coupled 3D beam in CI):
# ~1.5 minutes on an idle 2-core machine
CASES = [("peer", "chain1d-step"), ("router", "chain1d-step"), ("router", "beam3d"), ("peer", "beam3d")]


@pytest.mark.parametrize("topology,scene", CASES)
def test_a_run_across_hosts_equals_the_loopback_run(hosts, references, procs, tmp_path, topology, scene):
    scene_file, loopback = references(scene)
    out = tmp_path / "run"
    start_run(hosts, procs, topology, scene_file, out, f"mh-{topology}")
    codes = procs.wait(ROLES, timeout=300)
    assert codes == dict.fromkeys(ROLES, 0), {r: (codes[r], procs.log(r)[-1500:]) for r in ROLES}
    assert assert_same_results(out, loopback) > 10


_STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ", re.M)


def _logged_at(log: str, text: str) -> float | None:
    """The wall time of the first log line holding ``text``."""
    for line in log.splitlines():
        if text in line and _STAMP.match(line):
            return datetime.strptime(_STAMP.match(line).group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
    return None


@pytest.mark.parametrize("topology", ["router", "peer"])
def test_a_link_cut_mid_run_names_the_host_behind_it_and_leaves_no_process(hosts, procs, tmp_path, topology):
    scene = write_scene(tmp_path, "chain1d-step", "long.toml", {"time.duration": "400 us"})  # ~10x the step run
    out = tmp_path / "run"
    start_run(hosts, procs, topology, scene, out, f"cut-{topology}")
    deadline = time.monotonic() + 120
    while "affinity" not in procs.log("interface"):  # its set-up is over: it steps
        assert time.monotonic() < deadline and procs.procs["interface"].poll() is None, procs.log("interface")[-2000:]
        time.sleep(0.05)
    time.sleep(1.0)
    assert all(procs.procs[r].poll() is None for r in ROLES)  # mid-run
    cut_at = time.time()
    hosts.cut("dem")
    try:
        codes = procs.wait(ROLES, timeout=60)  # bounded: a process still running after this is an orphan
    finally:
        hosts.mend("dem")  # for the next test
    log = procs.log("interface")
    assert None not in codes.values(), (codes, log[-2000:])
    assert codes["interface"] != 0 and codes["cnem"] != 0 and codes["dem"] != 0, codes
    assert "participant 'dem' died" in log, log[-2000:]  # the culprit named
    with h5py.File(out / "interface.h5", "r") as f:
        assert f.attrs["status"] == "error" and "'dem'" in f.attrs["error"], dict(f.attrs)
    seen = _logged_at(log, "liveliness token of 'dem' lost")
    assert seen is not None, log[-2000:]
    print(f"\n{topology}: link of dem cut, interface saw it {seen - cut_at:.2f} s later; exit codes {codes}")


# A stranger on the cnem host: opens a session to ENDPOINT with the given certificate, key and password
# and, if it got in, publishes forged steps as dem for 3 s. Exit 0: refused (never saw the interface).
INTRUDER = """
import sys, time
from common.errors import TransportError, TransportTimeout
from common.transport import protocol as P
from common.transport.links import Links
from common.transport.session import Transport
import numpy as np
mode, endpoint, run_id, ca, cert, key, password = sys.argv[1:8]
links = Links(mode=mode, connect_timeout=4.0, tls_ca=ca, tls_cert=cert, tls_key=key, tls_mutual=True,
              user="dem" if password else "", password=password)
try:
    with Transport(run_id, "dem", connect=[endpoint], links=links) as tr:
        try:
            tr.wait_for(["interface"], timeout=4.0)
        except TransportTimeout:
            sys.exit(0)
        for n in range(60):
            tr.publish(P.to_interface("dem"), P.step(n + 1, np.full((21, 1), 1e3)))
            time.sleep(0.05)
        sys.exit(1)
except TransportError as exc:
    print("refused:", exc)
    sys.exit(0)
"""


@pytest.mark.parametrize("topology,scene", [("peer", "chain1d-step"), ("router", "chain1d-step"),
                                            ("router", "beam3d")])
def test_mutual_tls_across_hosts_equals_the_loopback_run_and_refuses_strangers(hosts, references, procs, tmp_path,
                                                                               topology, scene):
    """(c) every link TLS with mutual authentication (and through the router a password per process):
    the run equals the loopback one bit for bit; a stranger with a certificate of another CA (the
    deployment's CA certificate and dem's password in hand), and through the router one with dem's
    own certificate but a wrong password, never get in: the listener's log names the bad certificate,
    and the results show that none of their forged steps reached the interface."""
    from common.transport.certs import make_certificates

    scene_file, loopback = references(scene)
    certs, strange = tmp_path / "certs", tmp_path / "strange"
    make_certificates(certs, {"router": [hosts.addr("router")], "interface": [hosts.addr("interface")]})
    make_certificates(strange)
    out = tmp_path / "run"
    run_id = f"tls-{topology}"
    start_run(hosts, procs, topology, scene_file, out, run_id, certs=certs)
    listener = "router" if topology == "router" else "interface"
    endpoint = f"tls/{hosts.addr(listener)}:{PORT}"
    mode = "client" if topology == "router" else "peer"
    password = (certs / "dem.password").read_text().strip() if topology == "router" else ""
    attempts = {"foreign certificate": [str(certs / "ca.pem"), str(strange / "dem.pem"), str(strange / "dem.key"),
                                        password]}
    if topology == "router":
        attempts["wrong password"] = [str(certs / "ca.pem"), str(certs / "dem.pem"), str(certs / "dem.key"), "guess"]
    deadline = time.monotonic() + 120
    while "hello from dem" not in procs.log("interface"):  # the run is on
        assert time.monotonic() < deadline and procs.procs["interface"].poll() is None, procs.log("interface")[-2000:]
        time.sleep(0.05)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    for what, files in attempts.items():
        name = f"intruder-{what.replace(' ', '-')}"
        procs.start(name, hosts.run_in("cnem", [sys.executable, "-c", INTRUDER, mode, endpoint, run_id, *files]),
                    tmp_path / f"{name}.log", env=env)
    codes = procs.wait(ROLES + tuple(procs.procs)[-len(attempts):], timeout=300)
    assert {r: codes[r] for r in ROLES} == dict.fromkeys(ROLES, 0), {r: procs.log(r)[-1500:] for r in ROLES}
    for what in attempts:
        name = f"intruder-{what.replace(' ', '-')}"
        assert codes[name] == 0, (what, procs.log(name)[-1500:])  # refused
    assert "invalid peer certificate" in procs.log(listener), procs.log(listener)[-2000:]
    assert assert_same_results(out, loopback) > 10  # no forged step was used
    with h5py.File(out / "interface.h5", "r") as f:
        assert int(f.attrs["dropped_messages"]) == 0  # nothing of theirs even arrived
    for role in ROLES:  # the passwords never reach a log
        assert password == "" or password not in procs.log(role)
