"""What every part of the run report reads from a run folder's dict (:func:`common.io.results.read_run`):
a process's datasets and attributes, the run's name and label, and values made JSON-able."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

SOLVER_ROLES = ("dem", "cnem")
DEFAULT_CHECKPOINT = {"dem": "DemCheckPoint", "cnem": "CnemCheckPoint"}


def role_data(run: dict, role: str) -> dict | None:
    d = run.get(role)
    return d if isinstance(d, dict) else None


def array(d: dict | None, name: str) -> np.ndarray | None:
    """Dataset ``name`` of a process dict as a float array, or None if absent or empty."""
    if d is None or name not in d:
        return None
    arr = np.asarray(d[name])
    if arr.size == 0 or arr.dtype.kind not in "biuf":
        return None
    return arr.astype(float)


def finite_float(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def jsonable(obj: Any) -> Any:
    """Recursively convert numpy types and paths to JSON types; NaN/inf become None."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [jsonable(v) for v in obj.tolist()]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return finite_float(obj)
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


def run_attr(run: dict, key: str, *roles_attr: str) -> Any:
    """run.h5 attribute ``key``, else the first process-file attribute among ``roles_attr`` names."""
    attrs = run.get("attrs", {})
    if attrs.get(key) is not None:
        return attrs[key]
    for role in ("dem", "cnem", "interface"):
        d = role_data(run, role)
        if d is None:
            continue
        for k in roles_attr or (key,):
            if d["attrs"].get(k) is not None:
                return d["attrs"][k]
    return None


def scene_name(run: dict, run_dir: Path) -> str:
    """A human name for titles: run.h5 ``scene_name``, else name/title from the scene TOML, else the folder name."""
    name = run.get("attrs", {}).get("scene_name")
    if isinstance(name, str) and name.strip():
        return name.strip()
    text = run.get("scene") or ""
    if text:
        try:
            import tomllib
        except ModuleNotFoundError:  # Python 3.10
            try:
                import tomli as tomllib  # type: ignore[no-redef]
            except ModuleNotFoundError:
                tomllib = None  # type: ignore[assignment]
        if tomllib is not None:
            try:
                doc = tomllib.loads(text)
            except Exception:  # noqa: BLE001 - a malformed scene only costs the title
                doc = {}
            for table in (doc, doc.get("scene"), doc.get("meta"), doc.get("run")):
                if isinstance(table, dict):
                    for k in ("name", "title"):
                        if isinstance(table.get(k), str) and table[k].strip():
                            return table[k].strip()
    return run_dir.resolve().name


def run_label(run: dict, run_dir: Path) -> str:
    name = scene_name(run, run_dir)
    run_id = run_attr(run, "run_id")
    model = run_attr(run, "model")
    parts = [name]
    if run_id is not None and str(run_id) != name:
        parts.append(f"run {run_id}")
    if model:
        parts.append(f"model {model}")
    return " — ".join(parts)


def run_scene(run: dict):
    """The run's scene (run.h5's text, else a process file's), or None when absent or unreadable."""
    from common.errors import BdcoupleError
    from common.io.scene import loads_scene

    text = run.get("scene") or next((run[r]["attrs"].get("scene") for r in run.get("roles", [])
                                     if isinstance(run.get(r), dict) and run[r]["attrs"].get("scene")), None)
    if not text:
        return None
    try:
        return loads_scene(text)
    except BdcoupleError:
        return None
