"""Every dataset of a results file says its unit (``units``, SI), the same as docs/results-format.md."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import h5py
import pytest

from common.io.dataset_units import UNITS, units_of

DOC = Path(__file__).resolve().parents[1] / "docs" / "results-format.md"
BOOKKEEPING = {"_committed_rows"}  # the writer's own record of complete rows (docs: atomic rows), not data


def _doc_units() -> dict[str, str]:
    """dataset -> unit column of every table of the results format whose first column is `dataset`."""
    out: dict[str, str] = {}
    for line in DOC.read_text(encoding="utf-8").splitlines():
        m = re.match(r"\|\s*`([^`]+)`\s*\|[^|]*\|\s*([^|]*?)\s*\|", line)
        if m and "/" in m.group(1) or (m and m.group(1) in UNITS):
            out[m.group(1)] = m.group(2)
    return out


def _same(code: str | tuple, doc: str) -> bool:
    doc = doc.replace("–", "").strip()
    if isinstance(code, tuple):  # (3D, 1D): the doc names both
        return all(u in doc for u in code) or doc == "as lambda"
    return (code or "") == doc or (code == "1" and doc == "")


def test_the_table_is_the_documented_one():
    doc = _doc_units()
    missing = sorted(set(UNITS) - set(doc))
    assert not missing, f"datasets without a row in docs/results-format.md: {missing}"
    wrong = {k: (UNITS[k], doc[k]) for k in UNITS if not _same(UNITS[k], doc[k])}
    assert not wrong, wrong


def _run(tmp_path, name, *args):
    d = tmp_path / name
    p = subprocess.run([sys.executable, "-m", "common.cli.main", "run", *args, "--run-dir", str(d), "--no-progress",
                        "--report"], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    return d


def _check_file(path: Path, dim: int) -> int:
    n = 0
    with h5py.File(path, "r") as f:
        items = []
        f.visititems(lambda name, obj: items.append((name, obj)) if isinstance(obj, h5py.Dataset) else None)
        for name, ds in items:
            if name in BOOKKEEPING:
                continue
            key = re.sub(r"/\d+$", "", name)  # an XDMF sidecar's snapshot i of fields/<name>
            assert "units" in ds.attrs, f"{path.name}:{name} has no units"
            expected = "" if name == "topology" else units_of(key, dim)
            assert expected is not None, f"{path.name}:{name} is not in common.io.dataset_units"
            assert ds.attrs["units"] == expected, (path.name, name, ds.attrs["units"], expected)
            n += 1
    return n


@pytest.mark.integration
def test_real_runs_files_say_their_units(tmp_path):
    """A coupled 1D run (three files) and a coarse full CNEM torsion beam with its XDMF sidecar: every
    dataset has the table's unit, 1D's multipliers in N/m (3D: N/m^3)."""
    chain = _run(tmp_path, "chain", "chain1d-reflection")
    counts = {f.name: _check_file(f, 1) for f in sorted(chain.glob("*.h5")) if f.name != "run.h5"}
    assert set(counts) == {"dem.h5", "cnem.h5", "interface.h5"} and min(counts.values()) >= 3
    with h5py.File(chain / "interface.h5", "r") as f:
        assert f["multipliers/lambda"].attrs["units"] == "N/m"
    beam = _run(tmp_path, "beam", "validation-torsion", "--set", "model=cnem", "--set", "cnem.h=5mm",
                "--set", "time.duration=100us")
    assert _check_file(beam / "cnem.h5", 3) >= 10
    with h5py.File(beam / "cnem.h5", "r") as f:  # a torque: the check points record their rotation too
        assert f["checkpoints/rotation"].attrs["units"] == "rad"
        assert f["checkpoints/rotation"].shape[1] == len(f["checkpoints/names"])
    assert _check_file(beam / "cnem.xdmf.h5", 3) >= 3  # topology and the snapshots' views
