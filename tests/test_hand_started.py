"""The README's hand-started recipe, its exact commands, on loopback: a router from
compose/router.json5 and the three processes as clients couple, and give the launcher's results.

Only what cannot run here is changed: the router host is 127.0.0.1 and its port a free one (the
router's `--listen` replaces the file's tcp/0.0.0.0:7447), `compose/router.json5` is the repository's.
"""
from __future__ import annotations

import pytest

from common.transport.session import free_tcp_port
from hosts import BDCOUPLE, ROLES, ROOT, Processes, assert_same_results, launcher_run, readme_recipe, write_scene

pytestmark = pytest.mark.integration


def _localise(argv: list[str], port: int) -> list[str]:
    """A recipe line for loopback: <router-host> -> 127.0.0.1, port 7447 -> ``port``."""
    out = [a.replace("<router-host>", "127.0.0.1").replace(":7447", f":{port}") for a in argv]
    if out[1] == "router":
        out = [str(ROOT / a) if a == "compose/router.json5" else a for a in out]
        out += ["--listen", f"tls/127.0.0.1:{port}"]
    return out


def test_the_readme_router_recipe_couples_and_equals_the_launcher(tmp_path):
    """The recipe with its certificates: mutual TLS, a password per process (from the certs folder)."""
    recipe = readme_recipe()
    assert [line[:2] for line in recipe] == [["bdcouple", "certs"], ["bdcouple", "router"],
                                             *[["bdcouple", r] for r in ROLES], ["bdcouple", "index"]], recipe
    assert "--tls" in recipe[1] and "--tls-mutual" in recipe[1]
    for line in recipe[2:5]:  # the processes are clients of the router, over TLS
        assert line[line.index("--mode") + 1] == "client" and line[line.index("--connect") + 1] \
            == "tls/<router-host>:7447" and "--tls-mutual" in line, line
    write_scene(tmp_path, "chain1d-step")
    port = free_tcp_port()
    procs = Processes()
    certs = procs.start("certs", BDCOUPLE + _localise(recipe[0], port)[1:], tmp_path / "certs.log", cwd=tmp_path)
    assert certs.wait(timeout=120) == 0, procs.log("certs")
    try:
        router = procs.start("router", BDCOUPLE + _localise(recipe[1], port)[1:], tmp_path / "router.log",
                             cwd=tmp_path)
        for line in recipe[2:5]:
            procs.start(line[1], BDCOUPLE + _localise(line, port)[1:], tmp_path / f"{line[1]}.log", cwd=tmp_path)
        codes = procs.wait(ROLES, timeout=240)
        assert codes == dict.fromkeys(ROLES, 0), {r: (codes[r], procs.log(r)[-1500:]) for r in ROLES}
        assert router.poll() is None, procs.log("router")  # the router serves until it is stopped
    finally:
        procs.stop()
    index = procs.start("index", BDCOUPLE + recipe[5][1:], tmp_path / "index.log", cwd=tmp_path)
    assert index.wait(timeout=120) == 0, procs.log("index")
    run = tmp_path / "runs" / "r1"
    assert (run / "run.h5").is_file()
    launcher_run(tmp_path / "s.toml", tmp_path / "reference")
    assert assert_same_results(run, tmp_path / "reference") > 10
    passwords = [p.read_text().strip() for p in (tmp_path / "certs").glob("*.password")]
    assert len(passwords) == 3 and not any(pw in procs.log(r) for pw in passwords for r in ROLES + ("router",))


def test_a_client_listens_on_nothing_and_names_the_router_it_cannot_reach():
    from common.errors import TransportError
    from common.transport.links import Links
    from common.transport.session import Transport

    with pytest.raises(TransportError, match="a client listens on nothing"):
        Transport("t", "dem", listen=["tcp/127.0.0.1:1"], connect=["tcp/127.0.0.1:2"], links=Links(mode="client"))
    port = free_tcp_port()  # nobody listens there
    with pytest.raises(TransportError, match=f"mode=client.*tcp/127.0.0.1:{port}"):
        Transport("t", "dem", connect=[f"tcp/127.0.0.1:{port}"], links=Links(mode="client", connect_timeout=0.3))
    with pytest.raises(TransportError, match="transport mode must be one of peer, client"):
        Links(mode="router")


def test_clients_of_a_router_see_each_other_and_peers_of_it_do_not():
    """Zenoh 1.x: a router routes between its clients; between peers with no listen endpoint of their
    own it relays nothing (the reason the router topology uses clients)."""
    from common.errors import TransportTimeout
    from common.transport.links import Links
    from common.transport.session import Router, Transport

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with Router(listen=[ep]) as router:
        assert router.listen == (ep,)
        for mode, couples in (("client", True), ("peer", False)):
            with Transport(f"r-{mode}", "rx", connect=[ep], subscribe=["t"], links=Links(mode=mode)) as rx, \
                    Transport(f"r-{mode}", "tx", connect=[ep], links=Links(mode=mode)) as tx:
                if couples:
                    rx.wait_for(["tx"], timeout=10)
                    tx.wait_for(["rx"], timeout=10)
                    tx.publish("t", {"x": 1.5})
                    assert rx.recv("t", timeout=10) == {"x": 1.5}
                else:
                    with pytest.raises(TransportTimeout):
                        rx.wait_for(["tx"], timeout=1.5)


def test_the_router_listens_on_loopback_by_default():
    from common.transport.session import DEFAULT_ROUTER_LISTEN, router_config

    import json

    conf = router_config()
    assert json.loads(conf.get_json("listen/endpoints")) == [DEFAULT_ROUTER_LISTEN] == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("mode")) == "router"
    # compose's file: its own endpoint, the participants' lease (a silent process is dead after 3 s)
    conf = router_config(str(ROOT / "compose" / "router.json5"), tls={"tls_ca": "ca.pem", "tls_cert": "r.pem",
                                                                     "tls_key": "r.key"})
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 3000
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_bdcouple_run_stays_on_loopback_whatever_the_scene_says_for_hand_started_processes(tmp_path):
    """A scene written for a deployment (client mode, TLS, mutual, a password) still runs with
    `bdcouple run`: the launcher gives its processes plain peers on loopback (the run key signs)."""
    import subprocess

    from common.transport.certs import make_certificates

    make_certificates(tmp_path / "certs")
    out = subprocess.run(BDCOUPLE + ["run", "chain1d-step", "--set", "time.duration=5us", "--set", "transport.mode=client",
                                     "--set", f"transport.tls={tmp_path / 'certs'}", "--set", "transport.tls_mutual=true",
                                     "--set", f"transport.password_file={tmp_path / 'certs' / 'dem.password'}",
                                     "--run-dir", str(tmp_path / "run"), "--no-progress"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    import h5py

    for role in ROLES:
        with h5py.File(tmp_path / "run" / f"{role}.h5", "r") as f:
            assert f.attrs["status"] == "ok"
