"""The calibrations' cache files: one JSON object {"key": ..., <section>: ...} per result, the key holding
every input, so that a file is used only for exactly what it was computed for."""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import tempfile
from pathlib import Path
from typing import Callable, TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")


def read_keyed(path: Path, key: dict, section: str, from_json: Callable[[dict], T], what: str) -> T | None:
    """The ``section`` of ``path`` decoded by ``from_json`` if the file's key is ``key``; None (with a
    warning naming ``what``) if it holds another key or cannot be read."""
    try:
        d = json.loads(Path(path).read_text())
        if d.get("key") != key:
            log.warning("%s cache %s holds another result: recomputing", what, path)
            return None
        return from_json(d[section])
    except (OSError, KeyError, TypeError, ValueError) as exc:
        log.warning("%s cache %s unreadable (%s): recomputing", what, path, exc)
        return None


def write_keyed(path: Path, key: dict, section: str, value: dict, what: str) -> None:
    """Write {"key": key, section: value} to ``path`` atomically; a failure to write is a warning."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.stem + ".", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "w") as fh:
            json.dump({"key": key, section: value}, fh, indent=1, sort_keys=True)
        os.replace(tmp, path)
    except OSError as exc:
        log.warning("could not write the %s cache %s: %s", what, path, exc)


class CachedRecord:
    """Mixin of a cached dataclass with a ``from_cache`` flag: its JSON is every field but that flag."""

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("from_cache")
        return d
