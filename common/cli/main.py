"""The ``bdcouple`` command (``bdcouple --help`` lists every sub-command).

The CLI is a thin layer: what belongs to a process package is found by name through entry
points (:mod:`common.plugins`), so this module imports none of them and an external package can
add its own:

* ``bdcouple.participants``: ``bdcouple dem|cnem|interface``, a process of a run;
* ``bdcouple.commands``: further sub-commands (``advise``, ``calibrate``), each an object with
  ``HELP``, ``add_arguments(parser)`` and ``run(args) -> exit code``;
* ``bdcouple.studies``: ``bdcouple study NAME`` (see :mod:`interface_server.studies`);
* ``bdcouple.benchmarks``: ``bdcouple bench NAME`` besides ``transport``.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from common import plugins
from common.errors import BdcoupleError

log = logging.getLogger("bdcouple")

DEFAULT_SCENE = "paper-beam-reduced"
COMMANDS = "bdcouple.commands"
STUDIES = "bdcouple.studies"
PARTICIPANTS = "bdcouple.participants"
BENCHMARKS = "bdcouple.benchmarks"


def participant_entry(role: str):
    """The entry point callable of a participant role."""
    return plugins.load(PARTICIPANTS, role, "participant")


def _setup_logging(level: str, role: str | None = None) -> None:
    fmt = "%(asctime)s %(levelname)s " + (f"[{role}] " if role else "") + "%(name)s: %(message)s"
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), format=fmt, stream=sys.stderr)


EPILOG = """examples:
  bdcouple run                                  # the default scene, all three processes
  bdcouple run validation-bending --set model=coupled --report
  bdcouple compare runs/a runs/b                # did my change move the result?

exit codes: 0 done; 1 an error; 2 a bad scene, option or name (nothing started); 3 transport
(a message, a timeout); 4 a process died or stopped the run; 5 the solver (unstable, singular);
6 --resume: no checkpoint all the processes completed; 7 --resume: another scene; 8 the run folder could
not be written while the run ran (no space left, read-only; an unwritable or full folder found before the
start is 2); 130 interrupted (ctrl-C)
"""


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("bdcouple")
    except PackageNotFoundError:  # a source tree that was never installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bdcouple", description="DEM–CNEM bridging-domain co-simulation over Zenoh",
                                epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"bdcouple {_version()}")
    p.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a scene (built-in name or .toml file) with all its processes")
    r.add_argument("scene", nargs="?", default=None, help=f"scene name or file (default {DEFAULT_SCENE}; with "
                   "--resume: the run's own scene.toml)")
    r.add_argument("--resume", type=Path, default=None, metavar="RUN",
                   help="continue the run in folder RUN from the last checkpoint all its processes completed "
                        "(outputs.checkpoint_interval); exit 6: no such checkpoint, 7: another scene")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="change a scene field, with its unit (e.g. --set geometry.length=30mm); repeatable")
    r.add_argument("--out", type=Path, default=None, help="parent folder of the run folder (default: outputs.dir)")
    r.add_argument("--run-dir", type=Path, default=None, help="exact run folder to write")
    r.add_argument("--force", action="store_true", help="replace the run already in --run-dir (refused without it)")
    r.add_argument("--no-progress", action="store_true", help="no progress bars (logs and CI)")
    r.add_argument("--json", action="store_true", help="print the JSON summary at the end")
    r.add_argument("--report", action="store_true", help="also write the PNG report and, for 3D runs, <role>.xdmf")
    r.add_argument("--yes", action="store_true",
                   help="start a run estimated over an hour or 10^7 steps (refused without it)")

    for role in ("dem", "cnem", "interface"):
        q = sub.add_parser(role, help=f"run the {role} process of a run")
        q.add_argument("--scene", required=True, help="scene name or file")
        q.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                       help="change a scene field, with its unit (e.g. --set geometry.length=30mm); repeatable")
        q.add_argument("--run-id", required=True, help="the run's id, the same for its three processes")
        q.add_argument("--out", type=Path, required=True, help="run folder")
        q.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447")
        q.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                       help="an endpoint to dial (another process's --listen, or the router's); repeatable")
        q.add_argument("--resume-step", type=int, default=None, metavar="N",
                       help="restart from this process's checkpoint of step N in --out (the same --run-id)")
        if role == "dem":
            q.add_argument("--ranks", type=int, default=None, metavar="N",
                           help="the LAMMPS engine on N MPI ranks (dem.ranks; started under mpiexec -n N unless "
                                "already under MPI)")
        q.add_argument("--mode", choices=["peer", "client"], default=None,
                       help="peer: direct links (default: the scene's transport.mode); client: through a router "
                            "(bdcouple router), --connect its endpoint")
        q.add_argument("--tls", default=None, metavar="DIR",
                       help="TLS with a `bdcouple certs` folder (default: the scene's transport.tls); tls/ endpoints")
        q.add_argument("--tls-mutual", action="store_true", default=None,
                       help="mutual TLS: a listener accepts only peers with a certificate of the CA")
        q.add_argument("--password-file", default=None, metavar="FILE",
                       help="this role's password to the router (client mode; default transport.password_file, "
                            "else <role>.password of the --tls folder)")

    ro = sub.add_parser("router", help="run a Zenoh router: the processes of a run connect to it with --mode client")
    ro.add_argument("--config", type=Path, default=None, help="zenoh JSON5 configuration (e.g. compose/router.json5)")
    ro.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="replaces the configuration's endpoints (default tcp/127.0.0.1:7447)")
    ro.add_argument("--tls", type=Path, default=None, metavar="DIR",
                    help="TLS with the CA and router.pem/.key of a `bdcouple certs` folder (tls/ endpoints)")
    ro.add_argument("--tls-mutual", action="store_true", help="accept only clients with a certificate of the CA")
    ro.add_argument("--users", type=Path, default=None, metavar="FILE",
                    help="user:password dictionary (default: users.txt of the --tls folder): only those clients get in")

    ce = sub.add_parser("certs", help="make a CA and the certificates and passwords of a deployment (TLS)")
    from common.transport.certs import CertsCommand

    CertsCommand.add_arguments(ce)
    ce.set_defaults(command_run=CertsCommand.run)

    s = sub.add_parser("scenes", help="list the built-in scenes, or print one")
    s.add_argument("action", nargs="?", default="list", choices=["list", "show"], help="list (default) or show NAME")
    s.add_argument("name", nargs="?", help="show: the scene to print as a TOML file")

    c = sub.add_parser("check", help="validate a scene and print it resolved")
    c.add_argument("scene", help="scene name or file")
    c.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="change a scene field, with its unit (e.g. --set geometry.length=30mm); repeatable")

    ix = sub.add_parser("index", help="write run.h5 for a run whose processes were started by hand (several hosts)")
    ix.add_argument("run", type=Path, help="the run folder the processes wrote (their --out)")

    rp = sub.add_parser("report", help="plots and summary of a run folder")
    rp.add_argument("run", type=Path, help="a run folder (bdcouple run prints it)")
    rp.add_argument("--json", action="store_true", help="print the JSON summary instead of writing plots")
    rp.add_argument("--out", type=Path, default=None, help="folder for the PNGs (default: RUN/report)")

    st = sub.add_parser("study", help="parameter studies over the real processes (tables and figures)")
    st.add_argument("what", choices=list(plugins.registered(STUDIES)), help="the study")
    st.add_argument("--scene", default=None, help="speed-accuracy, stability: the beam scene (default validation-tension)")
    st.add_argument("--radius", default=None, help="3D studies: DEM mean radius, e.g. 0.6mm")
    st.add_argument("--duration", default=None, help="speed-accuracy: simulated time of every run, e.g. 150us")
    st.add_argument("--repeats", type=int, default=1,
                    help="speed-accuracy: timed passes over all the runs, one after the other (median and range)")
    st.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="speed-accuracy --scene notched-fracture: a scene change of every run; repeatable")
    st.add_argument("--out", type=Path, default=None, help="study folder (default: studies/<what>-<time>)")
    st.add_argument("--progress", action="store_true", help="show each run's progress bar")

    for name, ep in plugins.registered(COMMANDS).items():
        command = ep.load()
        q = sub.add_parser(name, help=command.HELP)
        command.add_arguments(q)
        q.set_defaults(command_run=command.run)

    vf = sub.add_parser("verify", help="the long verification runs (pytest -m slow), kept out of the default tests",
                        epilog="examples:\n  bdcouple verify            # the list, with durations\n"
                               "  bdcouple verify cnem\n  bdcouple verify validation_beam_dem_linear\n",
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    vf.add_argument("what", nargs="?", default=None,
                    help="a verification (dem, cnem, coupled, strength, spall: tests/test_verify_NAME.py) or a "
                         "pytest keyword of a slow test; none: the list")
    vf.add_argument("--all", dest="run_all", action="store_true", help="run every verification (hours)")
    vf.add_argument("--tests", type=Path, default=None, help="the tests folder (default: ./tests)")

    b = sub.add_parser("bench", help="benchmarks (ratios measured in one run)")
    b.add_argument("what", help="transport, or a solver benchmark registered under bdcouple.benchmarks (dem, cnem)")
    b.add_argument("--steps", type=int, default=None, help="steps (or round trips) to time")
    b.add_argument("--sizes", default=None, help="comma-separated problem sizes (solver benchmarks)")
    b.add_argument("--json", action="store_true", help="print the results as JSON")
    b.add_argument("--lammps", default=None, metavar="PYTHON", help="dem: also time LAMMPS under this Python")
    b.add_argument("--tls", action="store_true",
                   help="transport: the coupled step time through a router with and without mutual TLS, alternating")
    b.add_argument("--scene", default="chain1d-step", help="transport --tls: the scene (default chain1d-step)")
    b.add_argument("--repeats", type=int, default=2, help="transport --tls: runs of each kind (default 2)")
    _add_examples(sub)
    return p


#: two or three examples of each sub-command without its own (a plugin command may set EXAMPLES)
EXAMPLES = {
    "run": ["bdcouple run", "bdcouple run validation-tension --set model=dem --set dem.mean_radius=0.6mm",
            "bdcouple run chain1d-step --set outputs.checkpoint_interval=500 --run-dir runs/c1; "
            "bdcouple run --resume runs/c1"],
    "dem": ["bdcouple dem --scene chain1d-step --run-id hand1 --out runs/hand1 --listen tcp/127.0.0.1:7450 "
            "--connect tcp/127.0.0.1:7451"],
    "cnem": ["bdcouple cnem --scene chain1d-step --run-id hand1 --out runs/hand1 --mode client "
             "--connect tcp/127.0.0.1:7447"],
    "interface": ["bdcouple interface --scene chain1d-step --run-id hand1 --out runs/hand1 --mode client "
                  "--connect tcp/127.0.0.1:7447"],
    "router": ["bdcouple router", "bdcouple router --config compose/router.json5 --tls certs --tls-mutual"],
    "certs": ["bdcouple certs certs --host router=198.51.100.14", "bdcouple certs compose/certs"],
    "scenes": ["bdcouple scenes", "bdcouple scenes show validation-bending > my-beam.toml"],
    "check": ["bdcouple check my-beam.toml", "bdcouple check validation-tension --set material.E=70"],
    "index": ["bdcouple index runs/hand1"],
    "report": ["bdcouple report runs/<run>", "bdcouple report runs/<run> --json"],
    "study": ["bdcouple study speed-accuracy --scene validation-tension", "bdcouple study weights"],
    "advise": ["bdcouple advise validation-tension", "bdcouple advise spall-bar --check"],
    "calibrate": ["bdcouple calibrate --E 70GPa --nu 0.2", "bdcouple calibrate --E 70GPa --nu 0.2 --strength 50MPa"],
    "bench": ["bdcouple bench transport", "bdcouple bench transport --tls --repeats 3",
              "bdcouple bench dem --sizes 1000,4000", "bdcouple bench cnem --json"],
}


def _add_examples(sub) -> None:
    """Every sub-command's help ends with examples: its own (a plugin's epilog), or EXAMPLES'."""
    for name, sp in sub.choices.items():
        if sp.epilog or name not in EXAMPLES:
            continue
        sp.epilog = "examples:\n" + "".join(f"  {e}\n" for e in EXAMPLES[name])
        sp.formatter_class = argparse.RawDescriptionHelpFormatter


def _cmd_run(a) -> int:
    from common.cli.launcher import launch, preflight, refuse_oversized
    from common.cli.resolve import resolve_scene
    from common.io.scene import load_scene

    if a.resume is not None:  # the run's own folder, id and scene, from its checkpoints
        from common.cli.launcher import resume_run

        code, run_dir = resume_run(a.resume, a.scene, a.overrides, progress=not a.no_progress)
        return _after_run(a, code, run_dir)
    scene = load_scene(a.scene or DEFAULT_SCENE, a.overrides)
    out_root = a.out if a.out is not None else Path(scene.outputs.dir)
    # what the run will be, before anything is derived or started (a size refusal costs nothing)
    est = preflight(scene, out_root, a.run_dir, out_field="--out" if a.out is not None else "outputs.dir",
                    force=a.force)
    for line in est.lines():
        print(line, file=sys.stderr)
    refuse_oversized(scene, est, yes=a.yes)
    scene, _ = resolve_scene(scene, progress=not a.no_progress)
    if scene.regions.auto_record:   # regions.dem = "auto" chose the models: the estimate and the guard again
        from common.numerics import cost

        est = cost.estimate(scene)
        for line in est.lines():
            print(f"{line} (regions.dem = auto)", file=sys.stderr)
        refuse_oversized(scene, est, yes=a.yes)
    code, run_dir = launch(scene, out_root, progress=not a.no_progress, run_dir=a.run_dir, replace=a.force)
    if scene.regions.auto_record:   # regions.dem = "auto": the pre-run's criterion field and regions with the results
        from common.io.report_regions import store_record

        store_record(run_dir, scene.regions.auto_record)
    return _after_run(a, code, run_dir)


def _after_run(a, code: int, run_dir: Path) -> int:
    """What ``bdcouple run`` prints once its run ended: the folder and, if it ended well, the summary."""
    print(f"run folder: {run_dir}")
    if code == 0:
        from common.io.report import make_plots, summarize

        summary = summarize(run_dir)
        if a.report:
            from common.io.xdmf import write_run_xdmf

            for path in make_plots(run_dir):
                print(f"plot: {path}")
            for path in write_run_xdmf(run_dir):
                print(f"{path}  (ParaView, meshio)")
        if a.json:
            print(json.dumps(summary, indent=2))
        else:
            from common.io.summary_text import format_summary

            for line in format_summary(summary):  # named, in engineering units, deviations from theory in %
                print(line)
            for line in _time_split_lines(summary.get("time_split")):
                print(line)
    return code


def _time_split_lines(ts: dict | None) -> list[str]:
    """The report's per-process time split as a few readable lines."""
    if not ts:
        return []
    lines = []
    for role in ("dem", "cnem", "interface"):
        if role not in ts:
            continue
        parts = ", ".join(f"{k[:-len('_fraction')]} {100 * v:.0f} %" for k, v in sorted(ts[role].items())
                          if k.endswith("_fraction"))
        lines.append(f"  time per step {role:9s}      {1e3 * ts[role]['step_s']:.3f} ms ({parts})")
    signing = {r: ts[r]["signing_share"] for r in ("dem", "cnem", "interface") if "signing_share" in ts.get(r, {})}
    if signing:
        lines.append(f"  {'message signing (run key)':30s} "
                     + ", ".join(f"{r} {100 * v:.2f} %" for r, v in signing.items()) + " of the step loop")
    if "coupling_overhead_fraction" in ts:
        slow = ts["slowest_solver"]
        lines.append(f"  {'interface + messaging':30s} {100 * ts['coupling_overhead_fraction']:.1f} % of the step "
                     f"(the {slow} process's wait; round trip {1e3 * ts[slow].get('round_trip_s', 0.0):.3f} ms, "
                     f"{100 * ts[slow].get('overlap_fraction', 0.0):.0f} % of the step overlapped by its compute)")
    return lines


def participant_overrides(a) -> list[str]:
    """A process's --set lines, with ``--ranks N`` as ``dem.ranks=N`` (after them: the flag wins)."""
    ranks = getattr(a, "ranks", None)
    return list(a.overrides) + ([f"dem.ranks={ranks}"] if ranks is not None else [])


def _cmd_participant(a) -> int:
    from common.io.scene import load_scene
    from common.runtime.participant import ParticipantArgs

    from common.runtime.participant import guard_process

    guard_process()  # SIGTERM/SIGHUP/SIGINT and the launcher's death: a clean stop, files closed
    from common.transport import links

    scene = load_scene(a.scene, participant_overrides(a))
    t = scene.transport
    opts = links.resolve_options(t, a.mode, a.tls, a.tls_mutual, a.password_file)
    links.configure(links.from_options(a.command, connect_timeout=t.handshake_timeout, **opts))
    try:
        a.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # an unwritable or impossible --out: a usage error before anything starts
        from common.errors import UsageError

        raise UsageError(f"cannot create the run folder --out {a.out}: {exc.strerror or exc}") from None
    entry = participant_entry(a.command)
    entry(ParticipantArgs(scene, a.run_id, a.out, a.listen, a.connect, resume_step=a.resume_step, transport=opts))
    return 0


def _cmd_router(a) -> int:
    import signal
    import threading

    from common.transport.session import Router

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda *_: stop.set())
    from common.transport.links import certificate_files

    tls = certificate_files(a.tls, "router") if a.tls else None
    if a.tls and a.users is None and (a.tls / "users.txt").is_file():
        a.users = a.tls / "users.txt"  # the folder's dictionary: only its processes get in
    with Router(str(a.config) if a.config else None, a.listen, tls=tls, mutual=a.tls_mutual,
                users=str(a.users) if a.users else None) as router:
        log.info("router %s listening on %s", router.zid, ", ".join(router.listen))
        while not stop.wait(0.5):
            pass
    log.info("router stopped")
    return 0


def _cmd_scenes(a) -> int:
    from common.io.scene import builtin_scene_text, builtin_scenes

    if a.action == "show":
        if not a.name:
            raise BdcoupleError("scenes show needs a NAME: " + ", ".join(builtin_scenes()))
        sys.stdout.write(builtin_scene_text(a.name))
        return 0
    for name, desc in builtin_scenes().items():
        print(f"{name:28s} {desc}")
    return 0


def _cmd_check(a) -> int:
    from common.cli.launcher import check_output_dir, refuse_oversized
    from common.cli.resolve import resolve_scene
    from common.io.scene import load_scene
    from common.numerics import cost

    scene = load_scene(a.scene, a.overrides)
    check_output_dir(Path(scene.outputs.dir))
    est = cost.estimate(scene)
    scene, derived = resolve_scene(scene, progress=sys.stderr.isatty())
    if scene.regions.auto_record:   # regions.dem = "auto" chose the models: estimate what will run
        est = cost.estimate(scene)
    sys.stdout.write(scene.text)
    for line in derived:
        print(f"# derived: {line.replace('=', ' = ', 1)}", file=sys.stderr)
    print(f"# ok: model={scene.model}, processes: {', '.join(scene.roles)}", file=sys.stderr)
    for line in est.lines():
        print("# " + line, file=sys.stderr)
    if est.too_long:
        print(f"# bdcouple run refuses it without --yes (over {cost.format_duration(cost.MAX_WALL_S)} or "
              f"{cost.MAX_STEPS:,} steps)", file=sys.stderr)
    refuse_oversized(scene, est, yes=True)  # a run that cannot fit this machine's memory: exit 2 here too
    return 0


def _cmd_index(a) -> int:
    from common.cli.launcher import index_run

    print(index_run(a.run))
    return 0


def _cmd_report(a) -> int:
    from common.errors import UsageError

    if not a.run.is_dir():
        raise UsageError(f"run folder not found: {a.run}")
    from common.io.report import make_plots, summarize

    if a.json:
        print(json.dumps(summarize(a.run), indent=2))
        return 0
    from common.io.xdmf import write_run_xdmf

    for path in make_plots(a.run, a.out):
        print(path)
    for path in write_run_xdmf(a.run):
        print(f"{path}  (ParaView, meshio)")
    return 0


def default_study_dir(kind: str) -> Path:
    return Path("studies") / f"{kind}-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}"


def _cmd_study(a) -> int:
    out = a.out if a.out is not None else default_study_dir(a.what)
    study = plugins.load(STUDIES, a.what, "study")
    study(out, scene=a.scene, radius=a.radius, duration=a.duration, repeats=a.repeats, progress=a.progress,
          **({"overrides": a.overrides} if a.overrides else {}))
    print((out / "table.md").read_text(), end="")
    print(f"study folder: {out} (table.md, results.json, figure)")
    return 0


def _cmd_verify(a) -> int:
    from common.cli import verify

    return verify.run(a.what, a.tests, a.run_all)


def _cmd_bench(a) -> int:
    if a.what == "transport" and a.tls:
        from common.cli.bench_tls import bench_tls, format_tls_table

        result = bench_tls(a.scene, a.repeats)
        print(json.dumps(result, indent=2) if a.json else format_tls_table(result))
        return 0
    if a.what == "transport":
        from common.transport.bench import bench_transport, format_table

        rows = bench_transport(steps=a.steps or 2000)
        print(json.dumps(rows, indent=2) if a.json else format_table(rows))
        return 0
    found = plugins.registered(BENCHMARKS)
    if a.what not in found:
        raise BdcoupleError(f"unknown benchmark '{a.what}': transport, " + ", ".join(sorted(found)))
    argv = (["--steps", str(a.steps)] if a.steps else []) + (["--sizes", a.sizes] if a.sizes else []) + (
        ["--lammps", a.lammps] if a.lammps else [])
    return found[a.what].load()(argv + (["--json"] if a.json else []))


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    role = a.command if a.command in ("dem", "cnem", "interface") else None
    _setup_logging(a.log_level, role)
    handlers = {"run": _cmd_run, "scenes": _cmd_scenes, "check": _cmd_check, "report": _cmd_report,
                "bench": _cmd_bench, "study": _cmd_study, "router": _cmd_router, "index": _cmd_index, "verify": _cmd_verify,
                "dem": _cmd_participant, "cnem": _cmd_participant, "interface": _cmd_participant}
    try:
        return (handlers.get(a.command) or a.command_run)(a)
    except BdcoupleError as exc:
        log.error("%s", exc)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
