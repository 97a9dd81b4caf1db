"""The command line's own defects: each ends in a clean message and a documented exit code
(``bdcouple --help``'s epilog), never a traceback and never a silent success."""
from __future__ import annotations

import subprocess
import sys
from importlib.metadata import version

BDCOUPLE = [sys.executable, "-m", "common.cli.main"]


def _cli(*args, timeout=120):
    return subprocess.run(BDCOUPLE + list(args), capture_output=True, text=True, timeout=timeout)


def test_version_is_the_installed_package():
    p = _cli("--version")
    assert p.returncode == 0 and p.stdout.strip() == f"bdcouple {version('bdcouple')}"


def test_help_lists_exit_codes_and_examples():
    p = _cli("--help")
    assert p.returncode == 0
    for text in ("exit codes:", "2 a bad scene", "4 a process died", "examples:", "bdcouple compare"):
        assert text in p.stdout, text


def test_report_of_a_missing_folder(tmp_path):
    p = _cli("report", str(tmp_path / "nothere"))
    assert p.returncode == 2 and "run folder not found" in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_verify_names_and_refusals():
    # no name: the list with durations, and nothing run (exit 2, asks for --all)
    p = _cli("verify")
    assert p.returncode == 2 and "--all" in p.stderr and "Traceback" not in p.stderr, p.stderr
    for name in ("cnem", "dem", "coupled", "strength", "spall"):
        assert f"  {name} " in p.stderr, name
    # a word that is neither a verification file nor a keyword of any slow test: refused, with the list
    p = _cli("verify", "nosuch")
    assert p.returncode == 2 and "neither a verification nor a keyword" in p.stderr and "cnem" in p.stderr, p.stderr


def test_a_3d_scene_without_dim_names_dim(tmp_path):
    """A cylinder (or notched-box) scene whose file lacks ``dim = 3`` (dim defaults to 1): the error
    names the field to fix, dim, not the geometry's kind."""
    for scene in ("validation-tension", "notched-beam"):
        text = _cli("scenes", "show", scene).stdout
        lines = [ln for ln in text.splitlines() if not ln.startswith("dim")]
        assert len(lines) == len(text.splitlines()) - 1, "the built-in scene states its dim"
        f = tmp_path / f"{scene}.toml"
        f.write_text("\n".join(lines) + "\n", encoding="utf-8")
        p = _cli("check", str(f))
        assert p.returncode == 2 and "scene field 'dim' = 1" in p.stderr, p.stderr
        assert "'geometry.kind'" not in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_every_option_has_help_and_every_command_examples():
    """Walk the parser: each sub-command has its one-line purpose, each argument and option a help
    text, and the help ends with examples (a plugin command's own, or main's)."""
    import argparse

    from common.cli.main import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    purposes = {ca.dest: ca.help for ca in sub._choices_actions}
    for name, sp in sub.choices.items():
        assert purposes.get(name), f"{name}: no one-line purpose"
        bare = [a.option_strings or [a.dest] for a in sp._actions
                if not isinstance(a, argparse._HelpAction) and not a.help]
        assert not bare, f"bdcouple {name}: arguments without help: {bare}"
        assert sp.epilog and "examples:" in sp.epilog and f"bdcouple {name}" in sp.epilog, f"{name}: no examples"


def test_dem_ranks_flag_is_the_scene_field():
    """``bdcouple dem --ranks N`` is ``--set dem.ranks=N`` (after the --set lines: the flag wins)."""
    from common.cli.main import build_parser, participant_overrides
    from common.io.scene import load_scene

    a = build_parser().parse_args(["dem", "--scene", "validation-tension", "--run-id", "r", "--out", "o",
                                   "--set", "dem.engine=lammps", "--set", "dem.ranks=3", "--ranks", "2"])
    assert load_scene(a.scene, participant_overrides(a)).dem.ranks == 2
    b = build_parser().parse_args(["cnem", "--scene", "validation-tension", "--run-id", "r", "--out", "o"])
    assert participant_overrides(b) == [] and not hasattr(b, "ranks")


def test_a_process_with_an_impossible_out_folder():
    """``bdcouple dem --out`` onto a path that cannot be created: exit 2 naming it, no traceback."""
    p = _cli("dem", "--scene", "chain1d-step", "--run-id", "r", "--out", "/proc/bdcouple-nope/run")
    assert p.returncode == 2 and "cannot create the run folder" in p.stderr and "Traceback" not in p.stderr, p.stderr
