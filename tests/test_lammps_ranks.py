"""``bdcouple dem --ranks N`` with the LAMMPS engine: the ranks it starts under mpiexec get exactly its options.

``bdcouple dem`` resolves its transport options (``--mode``, ``--tls``, ``--tls-mutual``,
``--password-file``, each over the scene's ``transport`` section) into the process's Zenoh links; with
``dem.ranks = N`` it then starts ``python -m dem_solver.lammps.ranks`` under ``mpiexec -n N``, whose rank 0
speaks Zenoh in its place. What must hold: rank 0's links equal the parent's, option for option, whatever
the scene says (``bdcouple run`` overrides the scene's transport with ``--mode peer --tls "" ...``), and a
restart step reaches the ranks too. Checked through the real command line (``bdcouple dem`` parsed and run
up to the mpiexec it would start, which is caught), then the ranks' own command line parsed and resolved as
rank 0 does. Over real processes (LAMMPS installed): a coupled run through ``bdcouple router`` with mutual
TLS and a password per process, the dem on 2 ranks, equal to the same run peer to peer.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.io.scene import load_scene
from common.transport import links
from dem_solver.lammps import ranks

BDCOUPLE = [str(Path(sys.executable).parent / "bdcouple")]
if not Path(BDCOUPLE[0]).exists():  # running from a source checkout
    BDCOUPLE = [sys.executable, "-m", "common.cli.main"]


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    """A `bdcouple certs` folder (the CA, every role's certificate, key and router password)."""
    from common.transport.certs import make_certificates

    folder = tmp_path_factory.mktemp("certs")
    make_certificates(folder, {"router": ["127.0.0.1"], "interface": ["127.0.0.1"]})
    return folder


def _spawned(monkeypatch, tmp_path, argv):
    """Run ``bdcouple dem ARGV`` in this process up to the ``mpiexec`` it starts; returns (the parent's links,
    the parent's ParticipantArgs, the ranks' links as rank 0 makes them, the ranks' ParticipantArgs)."""
    from common.cli import main as cli
    from common.runtime import participant

    monkeypatch.setattr(links, "_CURRENT", links.current())  # the process's links back after the test
    monkeypatch.setattr(participant, "guard_process", lambda: None)  # no signal handlers in the test process
    monkeypatch.setattr(ranks, "mpiexec", lambda: "mpiexec")
    seen = {}
    entry = cli.participant_entry("dem")

    def capture(args):  # the real entry point (dem -> dem.lammps -> ranks.spawn), its args noted on the way
        seen["parent_args"] = args
        return entry(args)

    class Launched:
        def __init__(self, cmd, **kw):
            seen["cmd"], seen["parent"] = list(cmd), links.current()
            # the ranks' side, while the resolved scene file exists: parsed and resolved as rank 0 does it
            assert cmd[:3] == ["mpiexec", "-n", "2"] and cmd[3:6] == [sys.executable, "-m", "dem_solver.lammps.ranks"]
            child = ranks.participant_args(ranks.parser().parse_args(cmd[6:]))
            ranks._configure_links(child)
            seen["child"], seen["child_args"] = links.current(), child

        def wait(self, timeout=None):
            return 0

    monkeypatch.setattr(cli, "participant_entry", lambda role: capture)
    monkeypatch.setattr(ranks.subprocess, "Popen", Launched)
    a = cli.build_parser().parse_args(["dem", "--scene", "validation-tension", "--set", "dem.engine=lammps",
                                       "--ranks", "2", "--run-id", "r1", "--out", str(tmp_path / "run"),
                                       "--connect", "tcp/127.0.0.1:7447", *argv])
    assert cli._cmd_participant(a) == 0
    return seen["parent"], seen["parent_args"], seen["child"], seen["child_args"]


def _scene_transport(certs) -> list[str]:
    """A scene whose transport section says the opposite of the defaults: client, TLS, mutual, a password."""
    return ["--set", "transport.mode=client", "--set", f"transport.tls={certs}", "--set", "transport.tls_mutual=true",
            "--set", f"transport.password_file={certs / 'dem.password'}"]


@pytest.mark.parametrize("case", ["launcher", "flags", "scene", "tls-peer"])
def test_the_ranks_get_the_parent_s_transport_options(monkeypatch, tmp_path, certs, case):
    """Rank 0's links are the parent's, field for field (the password included), in four cases where dropping
    any one option changes them: ``launcher``: the scene says client/TLS/mutual/password and the flags say
    ``--mode peer --tls "" --password-file ""`` (as ``bdcouple run`` starts its processes: a dropped flag falls
    back to the scene's, another topology or a refusal); ``flags``: the defaults in the scene and every option
    given; ``scene``: every option from the scene (the folder's own password found there); ``tls-peer``: TLS
    and mutual TLS peer to peer from the flags; with a restart step."""
    argv = {"launcher": _scene_transport(certs) + ["--mode", "peer", "--tls", "", "--password-file", ""],
            "flags": ["--mode", "client", "--tls", str(certs), "--tls-mutual", "--password-file",
                      str(certs / "dem.password")],
            "scene": _scene_transport(certs),
            "tls-peer": ["--tls", str(certs), "--tls-mutual", "--resume-step", "40"]}[case]
    parent, parent_args, child, child_args = _spawned(monkeypatch, tmp_path, argv)
    want = {"launcher": ("peer", False, False, False), "flags": ("client", True, True, True),
            "scene": ("client", True, True, True), "tls-peer": ("peer", True, True, False)}[case]
    assert (parent.mode, parent.tls, parent.tls_mutual, bool(parent.password)) == want  # the parent's, as asked
    assert child == parent  # Links is a frozen dataclass: every field, the password's content too
    assert child_args.resume_step == parent_args.resume_step == (40 if case == "tls-peer" else None)
    assert (child_args.run_id, child_args.out_dir, child_args.listen, child_args.connect) == \
        (parent_args.run_id, parent_args.out_dir, parent_args.listen, parent_args.connect)
    assert child_args.scene.dem.ranks == 2 and child_args.scene.dem.engine == "lammps"


def test_the_rank_command_line_defaults_to_the_scene_as_bdcouple_dem_does(tmp_path, certs):
    """``python -m dem_solver.lammps.ranks`` started by hand (across hosts) without transport flags takes the
    scene's transport section, as ``bdcouple dem`` does; a flag wins over the scene; ``--no-tls-mutual`` too."""
    scene = tmp_path / "scene.toml"
    scene.write_text(load_scene("validation-tension", ["transport.mode=client", f"transport.tls={certs}",
                                                       "transport.tls_mutual=true"]).text)
    base = ["--scene", str(scene), "--run-id", "r", "--out", str(tmp_path)]
    got = ranks.participant_args(ranks.parser().parse_args(base)).transport
    assert got == {"mode": "client", "tls": str(certs), "tls_mutual": True, "password_file": ""}
    got = ranks.participant_args(ranks.parser().parse_args(base + ["--mode", "peer", "--no-tls-mutual"])).transport
    assert got == {"mode": "peer", "tls": str(certs), "tls_mutual": False, "password_file": ""}
    assert ranks.transport_argv(got) == ["--mode", "peer", "--tls", str(certs), "--password-file", "",
                                         "--no-tls-mutual"]


# ---------------------------------------------------------------------- real processes
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: a small coupled beam (~110 DEM particles, ~380 nodes): the tests/test_lammps.py one, shorter
SMALL = ["model=coupled", "geometry.diameter=20mm", "geometry.length=100mm", "dem.mean_radius=2mm", "cnem.h=5mm",
         "regions.dem_start=80mm", "coupling.L_B=10mm", "coupling.h_B=5mm", "coupling.weight=cubic",
         "coupling.eps=0.05", "coupling.l=auto", "regions.dem_lead=0", "time.duration=10us",
         "dem.engine=lammps", "dem.ranks=2"]


@pytest.mark.slow  # 20 s; the ranks' argv checks stay in the default run (bdcouple verify tls_router)
@pytest.mark.integration
def test_two_ranks_through_a_tls_router_with_passwords(tmp_path, certs):
    """The three processes started by hand, each a client of ``bdcouple router`` over mutual TLS with its own
    password, the dem on 2 MPI ranks: the run ends ok and its dem free-end history is the loopback run's
    (``bdcouple run``, peer to peer, the same 2 ranks) bit for bit - the transport changes no number. Any
    option the ranks lost would stop it: a peer or plain TCP rank 0 cannot reach a tls/ router, one without
    the password is refused by it."""
    from dem_solver.lammps import unavailable_reason

    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(f"LAMMPS engine unavailable: {reason}")
    import numpy as np

    from common.io.results import read_results

    sets = [a for s in SMALL for a in ("--set", s)]
    ref = tmp_path / "ref"
    out = subprocess.run(BDCOUPLE + ["run", "validation-tension", *sets, "--run-dir", str(ref), "--no-progress"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    run = tmp_path / "run"
    run.mkdir()
    (run / "scene.toml").write_text(load_scene("validation-tension", SMALL).text)
    endpoint = f"tls/localhost:{_free_port()}"
    tls = ["--tls", str(certs), "--tls-mutual"]
    procs = {}
    logs = {}
    try:
        logs["router"] = open(tmp_path / "router.log", "wb")
        procs["router"] = subprocess.Popen(BDCOUPLE + ["router", "--listen", endpoint, *tls, "--users",
                                                       str(certs / "users.txt")], stdout=logs["router"],
                                           stderr=subprocess.STDOUT)
        for role in ("interface", "cnem", "dem"):
            logs[role] = open(tmp_path / f"{role}.log", "wb")
            procs[role] = subprocess.Popen(
                BDCOUPLE + [role, "--scene", str(run / "scene.toml"), "--run-id", "tlsranks", "--out", str(run),
                            "--mode", "client", "--connect", endpoint, *tls,
                            "--password-file", str(certs / f"{role}.password")],
                stdout=logs[role], stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 300  # a deadlock guard, not a speed bound
        codes = {}
        while time.monotonic() < deadline and len(codes) < 3 and not any(codes.values()):  # a failure ends it
            for role in ("interface", "cnem", "dem"):
                if role not in codes and procs[role].poll() is not None:
                    codes[role] = procs[role].returncode
            time.sleep(0.2)
    finally:
        for role, p in procs.items():
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        for fh in logs.values():
            fh.close()
    text = {r: (tmp_path / f"{r}.log").read_text(errors="replace")[-3000:] for r in procs}
    assert codes == {"interface": 0, "cnem": 0, "dem": 0}, (codes, text)
    assert "2 rank(s)" in text["dem"], text["dem"]  # LAMMPS did run on the two ranks
    a, b = read_results(run / "dem.h5"), read_results(ref / "dem.h5")
    assert a["attrs"]["status"] == "ok"
    assert np.array_equal(a["free_end/displacement"], b["free_end/displacement"])
    for role in ("interface", "cnem", "dem"):  # the passwords never reach a log
        assert (certs / f"{role}.password").read_text().strip() not in text[role]
