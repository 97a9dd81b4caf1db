"""Crash-safe HDF5 results files, one per process, and the run index that ties them together.

This is the only module of bdcouple that imports :mod:`h5py`; everything else
(the solvers, the interface server, :mod:`common.io.report`) goes through
:class:`ResultFile` to write and through :func:`read_results` /
:func:`read_run` to read.

Layout of a run folder::

    run_dir/
        run.h5        index: root attributes of the run (+ "scene" = the TOML text)
                      and one HDF5 external link "/<role>" -> "<role file>:/"
        scene.toml    the scene text, for humans
        dem.h5        one file per process, written by a ResultFile
        cnem.h5
        interface.h5

Crash safety
------------
A :class:`ResultFile` is created with ``libver="latest"``; every static dataset
and every time series is declared first, then :meth:`ResultFile.start` turns
on SWMR (single-writer / multiple-reader) mode.  From then on HDF5 orders its
metadata writes so that the file on disk is consistent after every
:meth:`ResultFile.flush`, whatever happens to the writer afterwards.  A
process killed by SIGKILL therefore leaves a file that holds every row
flushed before the kill. A kill in the middle of a flush can leave a
series' new extent on disk without its data (fill rows: NaN, or 0 for
integers); each flush therefore ends by writing the rows per series
(dataset ``_committed_rows``, series names in its ``series`` attribute),
and :func:`read_results` drops what lies beyond.

What a reader needs for such a file (established by
``tests/test_results.py::test_sigkill_*``): the superblock of a file whose
writer died keeps its "file is open for (SWMR) writing" status flags, so a
plain ``h5py.File(path, "r")`` fails with "file is already open for write
(may use <h5clear file> to clear file consistency flags)".  ``locking=False``
does *not* help (the check is on the flags, not on the OS lock, and the OS
lock dies with the process).  Opening with ``swmr=True`` does work: an SWMR
reader accepts the SWMR-write flag and reads the consistent state.  For a
writer killed *before* :meth:`ResultFile.start` (flags = "open for write"
only) even ``swmr=True`` fails; :func:`read_results` then clears the status
flags -- the job of the ``h5clear`` tool -- in a temporary copy (the
superblock v2/v3 flags byte and its Jenkins lookup3 checksum) and reads the
copy, with a warning, since such a file was never guaranteed consistent.
The original file is never modified by a reader.

A full disk (or a folder gone read-only) makes a write fail: h5py raises
RuntimeError or OSError, which :class:`ResultFile` turns into
:class:`OutputError` (exit code 8) naming the file, the system's error
(``ENOSPC``) and the file system. No more rows are written; :meth:`ResultFile.close`
gives back the room set aside beside the file (:data:`RESERVE_BYTES`), in which
HDF5 closes it, every series is cut to its committed rows and the status is
written, so the file opens with a plain h5py (``tests/test_output_folders.py``).
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from common.errors import BdcoupleError
from common.io.dataset_units import units_of

log = logging.getLogger(__name__)

__all__ = [
    "ResultsError",
    "OutputError",
    "ResultFile",
    "write_run_index",
    "read_results",
    "read_run",
    "read_run_index",
    "repair_results",
    "last_row",
    "run_outcome",
    "RUN_INDEX_NAME",
    "SCENE_FILE_NAME",
]

RUN_INDEX_NAME = "run.h5"
SCENE_FILE_NAME = "scene.toml"
FORMAT_VERSION = 1

#: dataset of the rows per series complete on disk (hidden from :func:`read_results`)
COMMITTED = "_committed_rows"

#: Flush automatically when one series holds this many buffered rows ...
FLUSH_ROWS = 256
#: ... or when this many seconds have passed since the last flush (checked on append) ...
FLUSH_SECONDS = 0.5
#: ... or when the buffers hold this many bytes (large field snapshots).
FLUSH_BYTES = 32 * 2**20
#: Target size of one chunk of a time series, bytes.
_CHUNK_BYTES = 64 * 2**10
#: HDF5 chunk cache of each dataset of a file being written, bytes, with the chunks written whole
#: evicted first (``rdcc_w0 = 1``): the chunk being filled stays cached, the written ones go. HDF5's
#: default (1 MiB a dataset) keeps every chunk written until it is full: a writer's resident memory
#: grew by ~1 MiB per series over its first ~10^5 rows (the DEM of chain1d-step by 23.7 MiB over
#: 10^5 steps, ``bdcouple bench soak``); with two chunks it is flat after the first of them.
_CHUNK_CACHE_BYTES = 2 * _CHUNK_BYTES
_WRITER_CACHE = {"rdcc_nbytes": _CHUNK_CACHE_BYTES, "rdcc_w0": 1.0}

_RESERVED_NAMES = frozenset({"attrs", "dataset_attrs"})


class ResultsError(BdcoupleError):
    """A results file cannot be written or read as asked (bad name, shape, order of calls, corrupt file)."""


class OutputError(ResultsError):
    """The run folder cannot take a results file's writes: no space left (ENOSPC), a read-only or
    removed folder, a quota. The message names the file, the error and the file system (its mount
    point, type and free space). Exit code 8: the run stopped on its output, not on its physics."""

    exit_code = 8


#: bytes set aside beside each results file (``.<name>.reserve``, made with ``posix_fallocate``) and
#: given back when a write fails or the file closes: room for HDF5 to write the dirty chunk and
#: metadata it holds and to close the file, and for the final ``status``, on a full disk. Without it a
#: file that cannot be closed is left with its status flags set and its end of allocation beyond the
#: end of the file (unreadable, even by a cleared copy), and HDF5 crashes (SIGSEGV) in its exit
#: handler when it tries again. One chunk (:data:`_CHUNK_BYTES`) plus the metadata of a flush.
RESERVE_BYTES = 128 * 2**10


def reserve_path(path: str | os.PathLike) -> Path:
    """The reserve file of the results file ``path``."""
    p = Path(path)
    return p.parent / f".{p.name}.reserve"


def _errno_of(exc: BaseException) -> int | None:
    """The system's errno of a failed write: the one HDF5 puts in its message if there is one (h5py
    raises RuntimeError for a failed flush: "... errno = 28, error message = 'No space left on
    device' ...", and its OSError's errno may be HDF5's own), else the OSError's."""
    m = re.search(r"errno = (\d+)", str(exc))
    if m:
        return int(m.group(1))
    return exc.errno if isinstance(exc, OSError) and exc.errno else None


def describe_filesystem(path: str | os.PathLike) -> str:
    """``"tmpfs at /mnt/x (0 B free of 700 KiB)"``: the file system holding ``path`` (or its nearest
    existing ancestor), for an error message that names the disk."""
    p = Path(os.path.abspath(path))
    while not p.exists() and p.parent != p:
        p = p.parent
    mount = p
    while not os.path.ismount(mount) and mount.parent != mount:
        mount = mount.parent
    kind = "file system"
    try:
        with open("/proc/self/mounts", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                parts = line.split()
                if len(parts) >= 3 and parts[1].replace("\\040", " ") == str(mount):
                    kind = parts[2]  # the last mount on a point is the one in effect
    except OSError:
        pass
    try:
        st = os.statvfs(p)
        free, total = st.f_bavail * st.f_frsize, st.f_blocks * st.f_frsize
        room = f" ({_size(free)} free of {_size(total)})"
    except OSError:
        room = ""
    return f"{kind} at {mount}{room}"


def _size(b: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if b < 1024 or unit == "GiB":
            return f"{b:.0f} {unit}" if unit == "B" else f"{b:.1f} {unit}"
        b /= 1024
    return f"{b:.1f} TiB"  # pragma: no cover


def output_error(path: str | os.PathLike, what: str, exc: BaseException) -> OutputError:
    """An :class:`OutputError` for a failed write of ``path``: the system's error named (ENOSPC,
    EROFS, ...) and the file system it happened on."""
    import errno as errno_mod

    code = _errno_of(exc)
    if code:
        why = f"{os.strerror(code)} ({errno_mod.errorcode.get(code, code)})"
    else:
        why = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
    return OutputError(f"cannot {what} {path}: {why} on the {describe_filesystem(Path(path).parent)}")


def _make_reserve(path: Path) -> None:
    """Set :data:`RESERVE_BYTES` aside beside ``path`` (OutputError if even that does not fit)."""
    rp = reserve_path(path)
    try:
        fd = os.open(rp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.posix_fallocate(fd, 0, RESERVE_BYTES)
        finally:
            os.close(fd)
    except OSError as exc:
        with contextlib.suppress(OSError):
            rp.unlink()
        raise output_error(path, "set aside room for", exc) from None


def release_reserve(path: str | os.PathLike) -> bool:
    """Remove the reserve of results file ``path`` (gives its room back); whether there was one."""
    try:
        reserve_path(path).unlink()
        return True
    except FileNotFoundError:
        return False
    except OSError as exc:
        log.warning("could not remove %s: %s", reserve_path(path), exc)
        return False


# --------------------------------------------------------------------------- attributes


def _encode_attr(key: str, value: Any) -> Any:
    """Turn a Python value into something h5py stores as an attribute.

    str, bool, int, float, numpy scalars and small arrays are stored as they
    are; lists/tuples become arrays (lists of str become variable-length
    UTF-8 string arrays); dicts are JSON-encoded strings (decoded again by
    :func:`read_results`).  ``None`` is not representable and is skipped by
    the callers.
    """
    if isinstance(value, Mapping):
        return json.dumps(value, sort_keys=True, default=_json_default)
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (str, bytes, bool, int, float, np.generic)):
        return value
    if isinstance(value, (list, tuple, np.ndarray)):
        arr = np.asarray(value)
        if arr.dtype.kind in "OUS":
            return np.array([str(v) for v in arr.ravel()], dtype=h5py.string_dtype("utf-8")).reshape(arr.shape)
        return arr
    raise ResultsError(f"attribute '{key}' has unsupported type {type(value).__name__}: {value!r}")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _write_attrs(target: h5py.AttributeManager, attrs: Mapping[str, Any] | None) -> None:
    for key, value in (attrs or {}).items():
        if value is None:
            log.debug("attribute %r is None: not written", key)
            continue
        target[str(key)] = _encode_attr(str(key), value)


def _decode_attr(value: Any) -> Any:
    """Inverse of :func:`_encode_attr`: numpy scalars -> Python scalars, bytes -> str, JSON objects -> dict."""
    if isinstance(value, bytes):
        value = value.decode("utf-8", errors="replace")
    if isinstance(value, str):
        s = value.lstrip()
        if s.startswith("{"):
            try:
                decoded = json.loads(value)
            except ValueError:
                return value
            if isinstance(decoded, dict):
                return decoded
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray) and value.dtype.kind in "OS":
        return np.array([v.decode("utf-8", errors="replace") if isinstance(v, bytes) else str(v)
                         for v in value.ravel()], dtype=str).reshape(value.shape)
    return value


def _read_attrs(source: h5py.AttributeManager) -> dict[str, Any]:
    return {str(k): _decode_attr(v) for k, v in source.items()}


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not name.strip("/"):
        raise ResultsError(f"dataset name must be a non-empty string, got {name!r}")
    clean = name.strip("/")
    if clean in _RESERVED_NAMES:
        raise ResultsError(f"dataset name '{clean}' is reserved (it is a key of read_results())")
    return clean


# --------------------------------------------------------------------------- writer


class ResultFile:
    """One process's results file. Crash-safe: a process killed with SIGKILL mid-run
    leaves a file that opens and holds every row flushed before the kill.

    Life cycle::

        rf = ResultFile(path, "dem", {"run_id": ..., "dt": 1e-7, "n_steps": 5000, "model": "coupled", "dim": 1})
        rf.static("checkpoints/names", ["DemCheckPoint"])        # fixed data
        rf.series("time")                                          # (n,) float64
        rf.series("checkpoints/velocity", shape=(k,))              # (n, k)
        rf.start()                                                 # SWMR on: no more declarations
        for each step:
            rf.append("time", t); rf.append("checkpoints/velocity", v)   # buffered
        rf.close({"status": "ok", "wall_time_s": 12.3})

    Rows are buffered in memory and written by :meth:`flush`, which runs by
    itself when a series holds :data:`FLUSH_ROWS` rows, when the buffers hold
    :data:`FLUSH_BYTES` bytes, or on the first :meth:`append` that comes
    :data:`FLUSH_SECONDS` after the previous flush.  There is no background
    thread: a process about to block for a long time (waiting for a peer)
    should call :meth:`flush` itself if its latest rows must survive a kill
    during the wait.

    Used as a context manager, a clean exit closes with ``{"status": "ok"}``
    and an exception closes with ``{"status": "error", "error": "<type>: <msg>"}``
    (unless :meth:`close` was already called).  The instance is not thread-safe.
    """

    def __init__(self, path: str | os.PathLike, role: str, attrs: Mapping[str, Any] | None = None):
        """Create (truncate) the file at ``path`` and write the root attributes.

        Parameters
        ----------
        path : file to create; its parent folder is created if needed.
        role : "dem", "cnem" or "interface"; stored as root attribute ``role``.
        attrs : root attributes (str, numbers, small arrays; dicts are JSON-encoded; None values skipped).
        """
        self.path = Path(path)
        self.role = str(role)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise output_error(self.path, "create the folder of", exc) from None
        _make_reserve(self.path)
        try:
            self._f: h5py.File | None = h5py.File(self.path, "w", libver="latest", **_WRITER_CACHE)
        except (OSError, RuntimeError) as exc:
            release_reserve(self.path)
            raise output_error(self.path, "create results file", exc) from None
        self._failed: OutputError | None = None
        _write_attrs(self._f.attrs, {"format_version": FORMAT_VERSION, **dict(attrs or {}), "role": self.role})
        self._series: dict[str, h5py.Dataset] = {}
        self._row_shape: dict[str, tuple[int, ...]] = {}
        self._dtype: dict[str, np.dtype] = {}
        self._written: dict[str, int] = {}
        self._buffers: dict[str, list[np.ndarray]] = {}
        self._buffered_bytes = 0
        self._max_buffered_rows = 0
        self._last_flush = time.monotonic()
        self._in_row = 0
        self._started = False
        self._closed = False
        log.debug("created results file %s (role %s)", self.path, self.role)

    #: root attributes a run's end writes: a resumed file drops them (its new end writes them again)
    FINAL_ATTRS = ("status", "error", "wall_time_s", "build_s", "dropped_messages")

    @classmethod
    def reopen(cls, path: str | os.PathLike, role: str, rows: Mapping[str, int],
               attrs: Mapping[str, Any] | None = None) -> "ResultFile":
        """Continue the file of an interrupted run (checkpoint / restart): every series cut back to
        ``rows[name]`` rows (its rows at the checkpoint the run resumes from), the previous end's
        attributes (:data:`FINAL_ATTRS`, ``time_*``) removed, ``attrs`` written, SWMR mode on; then
        appends go on after those rows. A file whose writer was killed must be repaired first
        (:func:`repair_results`); a series with fewer rows than asked, or one missing from ``rows``,
        is refused (the file is not the checkpoint's)."""
        self = cls.__new__(cls)
        self.path = Path(path)
        self.role = str(role)
        flags = superblock_status_flags(self.path) if self.path.is_file() else None
        if not self.path.is_file():
            raise ResultsError(f"cannot continue results file {self.path}: it does not exist")
        if flags:
            raise ResultsError(f"cannot continue results file {self.path}: its writer did not close it "
                               f"(status flags 0x{flags:02x}; repair_results first)")
        _make_reserve(self.path)
        try:
            f = h5py.File(self.path, "a", libver="latest", **_WRITER_CACHE)
        except OSError as exc:
            release_reserve(self.path)
            raise ResultsError(f"cannot continue results file {self.path}: {exc}") from exc
        self._failed = None
        try:
            if COMMITTED not in f:
                raise ResultsError(f"{self.path}: no {COMMITTED} (the file was never started)")
            names = f[COMMITTED].attrs.get("series", "[]")
            names = json.loads(names.decode() if isinstance(names, bytes) else names)
            self._series, self._row_shape, self._dtype, self._written, self._buffers = {}, {}, {}, {}, {}
            for name in names:
                if name not in rows:
                    raise ResultsError(f"{self.path}: series '{name}' has no row count in the checkpoint")
                ds, n = f[name], int(rows[name])
                if ds.shape[0] < n:
                    raise ResultsError(f"{self.path}: series '{name}' holds {ds.shape[0]} rows, the checkpoint "
                                       f"{n}: the file is not the checkpoint's")
                ds.resize(n, axis=0)
                self._series[name], self._row_shape[name], self._dtype[name] = ds, tuple(ds.shape[1:]), ds.dtype
                self._written[name], self._buffers[name] = n, []
            self._names = list(names)
            self._committed = f[COMMITTED]
            self._committed[:] = np.array([self._written[k] for k in self._names], np.int64)
            self._on_disk = {k: self._written[k] for k in self._names}
            for key in list(f.attrs):
                if key in self.FINAL_ATTRS or (key.startswith("time_") and key.endswith(("_s", "_steps"))):
                    del f.attrs[key]
            _write_attrs(f.attrs, attrs)
            f.flush()
            f.swmr_mode = True
        except BaseException:
            f.close()
            release_reserve(self.path)
            raise
        self._f = f
        self._buffered_bytes = 0
        self._max_buffered_rows = 0
        self._last_flush = time.monotonic()
        self._in_row = 0
        self._started = True
        self._closed = False
        log.debug("continued results file %s (role %s)", self.path, self.role)
        return self

    def row_counts(self) -> dict[str, int]:
        """Rows of every series appended so far (written + buffered): what a checkpoint records."""
        return {k: self._written[k] + len(self._buffers[k]) for k in self._series}

    # ---------------------------------------------------------------- declarations

    def _require_declaring(self, what: str) -> h5py.File:
        if self._closed or self._f is None:
            raise ResultsError(f"{self.path}: cannot {what}: file is closed")
        if self._started:
            raise ResultsError(f"{self.path}: cannot {what} after start() (SWMR mode allows no new objects)")
        return self._f

    def _with_units(self, name: str, attrs: Mapping[str, Any] | None) -> dict[str, Any]:
        """A dataset's attributes with its ``units`` (:mod:`common.io.dataset_units`) unless given."""
        out = dict(attrs or {})
        dim = self._f.attrs.get("dim") if self._f is not None else None
        u = units_of(name, int(dim) if dim is not None else None)
        if u is not None and "units" not in out:
            out["units"] = u
        return out

    def static(self, name: str, array: Any, attrs: Mapping[str, Any] | None = None) -> None:
        """Write a fixed dataset, e.g. ``"fields/x"`` (N,) m or ``"checkpoints/names"`` (k,) str.

        ``array`` is anything :func:`numpy.asarray` accepts; a list/array of
        str is stored as variable-length UTF-8 strings.  Must be called
        before :meth:`start`.
        """
        f = self._require_declaring(f"write static dataset '{name}'")
        name = _check_name(name)
        if name in f:
            raise ResultsError(f"{self.path}: dataset '{name}' already exists")
        arr = np.asarray(array)
        if arr.dtype.kind in "OUS":
            arr = np.array([str(v) for v in arr.ravel()], dtype=h5py.string_dtype("utf-8")).reshape(arr.shape)
        ds = f.create_dataset(name, data=arr)
        _write_attrs(ds.attrs, self._with_units(name, attrs))

    def series(self, name: str, shape: tuple = (), dtype: Any = "f8",
               attrs: Mapping[str, Any] | None = None) -> None:
        """Declare a time series: a dataset of shape ``(0, *shape)``, maxshape ``(None, *shape)``, chunked.

        ``name`` may contain "/" groups (``"energy/kinetic"``,
        ``"checkpoints/velocity"``).  Each :meth:`append` adds one row of
        shape ``shape``.  Float series are filled with NaN, so a row whose
        extent reached the disk but whose data did not is recognisable.
        Must be called before :meth:`start`.
        """
        f = self._require_declaring(f"declare series '{name}'")
        name = _check_name(name)
        if name in f:
            raise ResultsError(f"{self.path}: dataset '{name}' already exists")
        try:
            row_shape = tuple(int(s) for s in (shape if isinstance(shape, (tuple, list)) else (shape,)))
        except (TypeError, ValueError) as exc:
            raise ResultsError(f"series '{name}': shape must be a tuple of ints, got {shape!r}") from exc
        if any(s < 0 for s in row_shape):
            raise ResultsError(f"series '{name}': negative dimension in shape {row_shape}")
        dt = np.dtype(dtype)
        if dt.kind not in "biufc":
            raise ResultsError(f"series '{name}': dtype must be numeric or bool, got {dt}")
        row_bytes = max(1, int(np.prod(row_shape, dtype=np.int64)) * dt.itemsize)
        chunk_rows = int(min(1024, max(1, _CHUNK_BYTES // row_bytes)))
        fill = np.nan if dt.kind in "fc" else 0
        ds = f.create_dataset(name, shape=(0, *row_shape), maxshape=(None, *row_shape),
                              chunks=(chunk_rows, *[max(1, s) for s in row_shape]), dtype=dt, fillvalue=fill)
        _write_attrs(ds.attrs, self._with_units(name, attrs))
        self._series[name] = ds
        self._row_shape[name] = row_shape
        self._dtype[name] = dt
        self._written[name] = 0
        self._buffers[name] = []

    def start(self) -> None:
        """End the declarations and switch to SWMR write mode (``f.swmr_mode = True``).

        From here on the file on disk is consistent after every flush.  Calling it twice is harmless.
        """
        if self._started:
            return
        f = self._require_declaring("start")
        # rows per series known to be complete on disk, written after their data in every flush: a kill
        # between a series' resize and its data leaves trailing fill rows, which the reader drops
        self._names = list(self._series)
        self._committed = f.create_dataset(COMMITTED, data=np.zeros(len(self._names), np.int64))
        self._committed.attrs["series"] = json.dumps(self._names)
        try:
            f.flush()
            f.swmr_mode = True
        except (OSError, RuntimeError) as exc:
            raise self._fail(exc) from None
        self._started = True
        self._on_disk = dict.fromkeys(self._names, 0)
        self._last_flush = time.monotonic()
        log.debug("%s: SWMR write mode on", self.path)

    # ---------------------------------------------------------------- rows

    def append(self, name: str, value: Any) -> None:
        """Buffer one row of series ``name`` (a copy of ``value``, so the caller may reuse its array).

        Different series may receive different numbers of rows (fields are
        sampled less often than energies).  May trigger :meth:`flush`.
        """
        if self._closed:
            raise ResultsError(f"{self.path}: append('{name}') on a closed file")
        key = name.strip("/") if isinstance(name, str) else name
        buf = self._buffers.get(key)
        if buf is None:
            raise ResultsError(f"{self.path}: series '{name}' was not declared (declared: {sorted(self._series)})")
        try:
            row = np.array(value, dtype=self._dtype[key], copy=True)
        except (TypeError, ValueError) as exc:
            raise ResultsError(f"{self.path}: series '{key}': cannot convert {type(value).__name__} "
                               f"to {self._dtype[key]}: {exc}") from exc
        if row.shape != self._row_shape[key]:
            raise ResultsError(f"{self.path}: series '{key}' expects rows of shape {self._row_shape[key]}, "
                               f"got {row.shape}")
        buf.append(row)
        self._buffered_bytes += row.nbytes
        if len(buf) > self._max_buffered_rows:
            self._max_buffered_rows = len(buf)
        if not self._in_row and self._flush_due():
            self.flush()

    def _flush_due(self) -> bool:
        return (self._max_buffered_rows >= FLUSH_ROWS or self._buffered_bytes >= FLUSH_BYTES
                or time.monotonic() - self._last_flush >= FLUSH_SECONDS)

    @contextlib.contextmanager
    def row(self):
        """The appends inside are one record: never flushed apart (an automatic flush waits for
        the end of the block), and dropped together if the block raises (a stop signal between
        two series). So every series of a record has the same length on disk after any stop."""
        mark = {k: len(b) for k, b in self._buffers.items()}
        self._in_row += 1
        try:
            yield self
        except BaseException:
            for k, n in mark.items():
                buf = self._buffers[k]
                self._buffered_bytes -= sum(r.nbytes for r in buf[n:])
                del buf[n:]
            raise
        finally:
            self._in_row -= 1
        if not self._in_row and not self._closed and self._flush_due():
            self.flush()

    def rows(self, name: str) -> int:
        """Number of rows of series ``name`` appended so far (written + buffered)."""
        key = name.strip("/")
        if key not in self._series:
            raise ResultsError(f"{self.path}: series '{name}' was not declared")
        return self._written[key] + len(self._buffers[key])

    def flush(self) -> None:
        """Write every buffered row (resize + assign per series), flush each dataset and the file.

        After it returns, the rows are on disk in a consistent state (in SWMR
        mode, i.e. after :meth:`start`) and survive a SIGKILL of the process.
        """
        if self._closed or self._f is None:
            return
        if self._failed is not None:  # the disk refused a write: no more (the file keeps its committed rows)
            raise self._failed
        try:
            for key, buf in self._buffers.items():
                if not buf:
                    continue
                ds = self._series[key]
                n0 = self._written[key]
                block = np.stack(buf) if len(buf) > 1 else buf[0][np.newaxis, ...]
                ds.resize(n0 + block.shape[0], axis=0)
                ds[n0:n0 + block.shape[0]] = block
                ds.flush()
                self._written[key] = n0 + block.shape[0]
                buf.clear()
            self._f.flush()
            if self._started:
                committed = np.array([self._written[k] for k in self._names], np.int64)
                self._committed[:] = committed
                self._committed.flush()
                self._f.flush()
                self._on_disk = dict(zip(self._names, committed.tolist()))
        except (OSError, RuntimeError) as exc:  # h5py raises RuntimeError for a failed dataset flush
            raise self._fail(exc) from None
        self._buffered_bytes = 0
        self._max_buffered_rows = 0
        self._last_flush = time.monotonic()

    # ---------------------------------------------------------------- closing

    def close(self, final_attrs: Mapping[str, Any] | None = None) -> None:
        """Flush and close; then, if ``final_attrs``, reopen in "a" mode (not SWMR) and write them as root attributes.

        Typical final attributes: ``status`` ("ok"/"error"), ``wall_time_s``,
        ``error`` (message).  Idempotent: later calls do nothing.
        """
        if self._closed:
            return
        failed_before = self._failed  # the caller is handling it: not raised again
        try:
            if failed_before is None:
                self.flush()
        except OutputError:
            pass  # self._failed holds it
        finally:
            self._closed = True
            f, self._f = self._f, None
            self._committed = None
            release_reserve(self.path)  # the room to close in (HDF5 writes what it holds), and for the status
            if f is not None and self._failed is not None and self._started:
                # a flush cut short: every series back to its committed rows, so that a plain reader
                # too sees records whole (series of one length); shrinking needs no room
                for name, n in self._on_disk.items():
                    with contextlib.suppress(OSError, RuntimeError, ValueError):
                        if self._series[name].shape[0] > n:
                            self._series[name].resize(n, axis=0)
            if f is not None:
                try:
                    f.close()
                except (OSError, RuntimeError) as exc:
                    self._failed = self._failed or output_error(self.path, "close results file", exc)
        failed = self._failed
        if final_attrs:
            if failed is not None:  # a file that could not take all its rows is never "ok"
                final_attrs = {**final_attrs, "status": "error",
                               "error": final_attrs.get("error") if final_attrs.get("status") == "error"
                               and final_attrs.get("error") else f"{type(failed).__name__}: {failed}"}
            try:
                with h5py.File(self.path, "a", libver="latest") as g:
                    _write_attrs(g.attrs, final_attrs)
            except (OSError, RuntimeError) as exc:
                err = output_error(self.path, "write the final attributes of", exc)
                if failed_before is None:
                    raise err from None
                log.error("%s", err)
        if failed is not None and failed_before is None:
            raise failed
        log.debug("closed results file %s", self.path)

    def _fail(self, exc: BaseException) -> OutputError:
        """A write of the file failed: remember it (no more writes) and name it. The reserve is given
        back when the file closes, not now (another writer on the disk would take it first)."""
        self._failed = output_error(self.path, "write results file", exc)
        log.error("%s", self._failed)
        return self._failed

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    def __enter__(self) -> "ResultFile":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._closed:
            return
        if exc_type is None:
            self.close({"status": "ok"})
        else:
            self.close({"status": "error", "error": f"{exc_type.__name__}: {exc}"})

    def __repr__(self) -> str:
        state = "closed" if self._closed else ("swmr" if self._started else "declaring")
        return f"ResultFile({str(self.path)!r}, role={self.role!r}, {state})"


# --------------------------------------------------------------------------- run index


def _resolve_member(run_dir: Path, p: str | os.PathLike) -> Path:
    """Absolute path of a process file given to :func:`write_run_index` (relative paths: to run_dir, else to cwd)."""
    p = Path(p)
    if p.is_absolute():
        return p
    in_run = run_dir / p
    if in_run.exists() or not p.exists():
        return in_run.resolve()
    return p.resolve()


def write_run_index(run_dir: str | os.PathLike, files: Mapping[str, str | os.PathLike],
                    scene_text: str, attrs: Mapping[str, Any] | None = None) -> Path:
    """Write ``run_dir/run.h5`` (the run index) and ``run_dir/scene.toml``; return the path of run.h5.

    run.h5 holds the root attributes ``attrs`` (model, source_side,
    load_kind, wall_time_s, steps, dt, ...) plus ``scene`` = ``scene_text``,
    and for each ``role -> file`` of ``files`` an :class:`h5py.ExternalLink`
    ``"/<role>" -> (<file relative to run_dir>, "/")``, so that the folder can
    be moved as a whole.  A relative file path is taken relative to
    ``run_dir`` (or to the current directory if it exists only there).  The
    process files need not exist yet.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    index = run_dir / RUN_INDEX_NAME
    root = run_dir.resolve()
    # each written beside and renamed over the old one: a full disk leaves the previous run.h5 whole
    tmp = run_dir / f".{RUN_INDEX_NAME}.tmp"
    try:
        with h5py.File(tmp, "w", libver="latest") as f:
            _write_attrs(f.attrs, {"format_version": FORMAT_VERSION, **dict(attrs or {})})
            f.attrs["scene"] = str(scene_text)
            for role, file in files.items():
                role = _check_name(str(role))
                target = _resolve_member(run_dir, file)
                rel = Path(os.path.relpath(target, root)).as_posix()
                f[role] = h5py.ExternalLink(rel, "/")
        os.replace(tmp, index)
        tmp = run_dir / f".{SCENE_FILE_NAME}.tmp"
        tmp.write_text(str(scene_text), encoding="utf-8")
        os.replace(tmp, run_dir / SCENE_FILE_NAME)
    except (OSError, RuntimeError) as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise output_error(index if tmp.name.endswith(".h5.tmp") else run_dir / SCENE_FILE_NAME, "write", exc) from None
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    log.debug("wrote run index %s with roles %s", index, sorted(files))
    return index


# --------------------------------------------------------------------------- reading


# Superblock versions 2 and 3: signature(8) version(1) sizeof_offsets(1) sizeof_lengths(1) flags(1)
# base(O) ext(O) eof(O) root(O) checksum(4).  Flag bits: 0x01 open for write, 0x04 open for SWMR write.
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_SB_FLAGS_OFFSET = 11


def _rot(x: int, k: int) -> int:
    return ((x << k) | (x >> (32 - k))) & 0xFFFFFFFF


def _lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 ``hashlittle``, the checksum HDF5 uses for its metadata."""
    m = 0xFFFFFFFF
    length = len(data)
    a = b = c = (0xDEADBEEF + length + initval) & m
    i = 0
    while length > 12:
        a = (a + int.from_bytes(data[i:i + 4], "little")) & m
        b = (b + int.from_bytes(data[i + 4:i + 8], "little")) & m
        c = (c + int.from_bytes(data[i + 8:i + 12], "little")) & m
        a = (a - c) & m; a ^= _rot(c, 4); c = (c + b) & m    # noqa: E702
        b = (b - a) & m; b ^= _rot(a, 6); a = (a + c) & m    # noqa: E702
        c = (c - b) & m; c ^= _rot(b, 8); b = (b + a) & m    # noqa: E702
        a = (a - c) & m; a ^= _rot(c, 16); c = (c + b) & m   # noqa: E702
        b = (b - a) & m; b ^= _rot(a, 19); a = (a + c) & m   # noqa: E702
        c = (c - b) & m; c ^= _rot(b, 4); b = (b + a) & m    # noqa: E702
        i += 12
        length -= 12
    if length == 0:
        return c
    tail = data[i:] + bytes(12 - length)
    a = (a + int.from_bytes(tail[0:4], "little")) & m
    b = (b + int.from_bytes(tail[4:8], "little")) & m
    c = (c + int.from_bytes(tail[8:12], "little")) & m
    c ^= b; c = (c - _rot(b, 14)) & m   # noqa: E702
    a ^= c; a = (a - _rot(c, 11)) & m   # noqa: E702
    b ^= a; b = (b - _rot(a, 25)) & m   # noqa: E702
    c ^= b; c = (c - _rot(b, 16)) & m   # noqa: E702
    a ^= c; a = (a - _rot(c, 4)) & m    # noqa: E702
    b ^= a; b = (b - _rot(a, 14)) & m   # noqa: E702
    c ^= b; c = (c - _rot(b, 24)) & m   # noqa: E702
    return c


def superblock_status_flags(path: str | os.PathLike) -> int | None:
    """File consistency flags of a superblock v2/v3 at offset 0 (0x01 write, 0x04 SWMR write), or None."""
    with open(path, "rb") as fh:
        head = fh.read(12)
    if len(head) < 12 or head[:8] != _HDF5_SIGNATURE or head[8] not in (2, 3):
        return None
    return head[_SB_FLAGS_OFFSET]


def _clear_status_flags(path: Path) -> None:
    """Zero the superblock status flags of ``path`` in place and fix the superblock checksum (like ``h5clear -s``)."""
    with open(path, "r+b") as fh:
        head = fh.read(12)
        if len(head) < 12 or head[:8] != _HDF5_SIGNATURE or head[8] not in (2, 3):
            raise ResultsError(f"{path}: not an HDF5 file with a version 2/3 superblock at offset 0")
        size_off = head[9]
        sb_len = 12 + 4 * size_off
        fh.seek(0)
        sb = bytearray(fh.read(sb_len + 4))
        if len(sb) != sb_len + 4:
            raise ResultsError(f"{path}: truncated superblock")
        stored = int.from_bytes(sb[sb_len:], "little")
        if _lookup3(bytes(sb[:sb_len])) != stored:
            raise ResultsError(f"{path}: superblock checksum mismatch, file is corrupt")
        sb[_SB_FLAGS_OFFSET] = 0
        sb[sb_len:] = _lookup3(bytes(sb[:sb_len])).to_bytes(4, "little")
        fh.seek(0)
        fh.write(sb)


def _read_open_file(f: h5py.File) -> dict[str, Any]:
    out: dict[str, Any] = {"attrs": _read_attrs(f.attrs), "dataset_attrs": {}}

    def visit(name: str, obj: Any) -> None:
        if isinstance(obj, h5py.Dataset):
            if h5py.check_string_dtype(obj.dtype) is not None:
                raw = obj.asstr()[()]
                arr = np.array(raw, dtype=str) if np.ndim(raw) else np.array(str(raw))
            else:
                arr = obj[()]
            out[name] = np.asarray(arr)
            if len(obj.attrs):
                out["dataset_attrs"][name] = _read_attrs(obj.attrs)

    f.visititems(visit)
    committed = out.pop(COMMITTED, None)
    if committed is not None:  # drop rows whose extent reached the disk before their data (writer killed)
        names = out["dataset_attrs"].pop(COMMITTED, {}).get("series", "[]")
        names = json.loads(names) if isinstance(names, str) else list(names)
        for name, n in zip(names, np.asarray(committed).tolist()):
            if name in out and out[name].shape[0] > n:
                out[name] = out[name][:n]
    return out


def read_results(path: str | os.PathLike) -> dict[str, Any]:
    """Read a whole results file into memory.

    Returns ``{"attrs": {root attributes}, "dataset_attrs": {dataset path: {attributes}},
    "<dataset path>": np.ndarray, ...}`` with dataset paths like
    ``"energy/kinetic"`` (no leading "/").  Numeric attributes come back as
    Python scalars or arrays, strings as str (JSON objects as dict), string
    datasets as numpy ``str`` arrays.  A file without a ``status`` attribute
    was not closed with final attributes (the writer may still be running or
    may have been killed).

    Works on files of a running SWMR writer and of a writer killed by
    SIGKILL: tries a plain read-only open, then an SWMR-reader open
    (``swmr=True``), then -- for a writer that died before SWMR mode -- a
    temporary copy with cleared superblock status flags (logged as a
    warning; the copy's content is whatever reached the disk).

    Raises FileNotFoundError (with the path) if there is no file, and
    :class:`ResultsError` if it cannot be read as HDF5.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"results file not found: {path}")
    errors: list[str] = []
    for mode, kwargs in (("plain", {}), ("swmr", {"swmr": True})):
        try:
            f = h5py.File(path, "r", **kwargs)
        except OSError as exc:
            errors.append(f"{mode}: {exc}")
            continue
        with f:
            data = _read_open_file(f)
        if mode != "plain":
            log.info("%s: opened as SWMR reader (writer still running or killed)", path)
        return data
    flags = superblock_status_flags(path)
    if not flags:
        raise ResultsError(f"cannot read results file {path}: {'; '.join(errors)}")
    log.warning("%s: status flags 0x%02x set and no SWMR writer: reading a copy with cleared flags "
                "(the writer died before SWMR mode; content may be incomplete)", path, flags)
    fd, tmp_name = tempfile.mkstemp(suffix=".h5", prefix="bdcouple-read-")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        shutil.copyfile(path, tmp)
        _clear_status_flags(tmp)
        try:
            with h5py.File(tmp, "r") as f:
                return _read_open_file(f)
        except OSError as exc:
            errors.append(f"cleared-flags copy: {exc}")
            raise ResultsError(f"cannot read results file {path}: {'; '.join(errors)}") from exc
    finally:
        tmp.unlink(missing_ok=True)


def last_row(path: str | os.PathLike, name: str) -> tuple[int, Any] | None:
    """(rows, last row) of series ``name`` of a results file, read as an SWMR reader while its writer
    writes (only that series' extent and last row: cheap to poll), or None while the file or the
    series is not there or has no row yet (a soak benchmark follows a run's steps with it)."""
    try:
        with h5py.File(path, "r", swmr=True) as f:
            ds = f[name]
            n = int(ds.shape[0])
            return (n, ds[n - 1]) if n else None
    except (OSError, KeyError, RuntimeError):
        return None


def repair_results(path: str | os.PathLike, reason: str) -> bool:
    """Make the file of a writer known to be dead readable by a plain ``h5py.File(path, "r")``.

    A file left in SWMR-write mode (its writer killed after :meth:`ResultFile.start`) is
    consistent up to its last flush: its status flags are cleared in place (as ``h5clear -s``),
    every series is cut back to its committed rows (a kill in the middle of a flush leaves some
    extended, see the module docstring) and, if it has no ``status``, it gets
    ``status = "error"`` and ``error = reason``.  A file
    whose writer died before SWMR mode is left alone (it may be inconsistent;
    :func:`read_results` reads a cleared copy).  Returns whether the file was changed.  Only
    call it once the writer has exited: clearing the flags of a live writer's file breaks it."""
    path = Path(path)
    flags = superblock_status_flags(path)
    if not flags or not flags & 0x04:
        return False
    _clear_status_flags(path)
    try:
        with h5py.File(path, "a", libver="latest") as f:
            if COMMITTED in f:  # a kill mid-flush: series extended beyond their committed rows are cut back
                names = f[COMMITTED].attrs.get("series", "[]")
                names = json.loads(names.decode() if isinstance(names, bytes) else names)
                for name, n in zip(names, f[COMMITTED][()].tolist()):
                    if name in f and f[name].shape[0] > n:
                        f[name].resize(int(n), axis=0)
            if "status" not in f.attrs:
                _write_attrs(f.attrs, {"status": "error", "error": str(reason)})
    except OSError as exc:
        raise ResultsError(f"cannot write the status of {path}: {exc}") from exc
    return True


def read_run_index(run_dir: str | os.PathLike) -> dict[str, Any]:
    """The root attributes of ``run_dir/run.h5`` (without ``scene``), not the process files."""
    index = Path(run_dir) / RUN_INDEX_NAME
    if not index.is_file():
        raise FileNotFoundError(f"run index not found: {index}")
    try:
        with h5py.File(index, "r") as f:
            attrs = _read_attrs(f.attrs)
    except OSError as exc:
        raise ResultsError(f"cannot read run index {index}: {exc}") from exc
    attrs.pop("scene", None)
    return attrs


def read_run(run_dir: str | os.PathLike) -> dict[str, Any]:
    """Read a run folder written around :func:`write_run_index`.

    Returns ``{"attrs": run.h5 root attributes (without "scene"), "scene": TOML text,
    "roles": [linked roles read], "missing_roles": [linked roles whose file is absent],
    "<role>": read_results(<role file>), ...}``.  Each process file is opened
    directly (not through the external link) so that files of killed SWMR
    writers are readable.  A linked file that does not exist is logged and
    listed in ``missing_roles``.

    Raises FileNotFoundError (with the path) if the folder or its run.h5 is missing.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run folder not found: {run_dir}")
    index = run_dir / RUN_INDEX_NAME
    if not index.is_file():
        raise FileNotFoundError(f"run index not found: {index}")
    links: dict[str, str] = {}
    try:
        with h5py.File(index, "r") as f:
            attrs = _read_attrs(f.attrs)
            for key in f.keys():
                link = f.get(key, getlink=True)
                if isinstance(link, h5py.ExternalLink):
                    links[key] = link.filename
    except OSError as exc:
        raise ResultsError(f"cannot read run index {index}: {exc}") from exc
    scene = attrs.pop("scene", None)
    if scene is None and (run_dir / SCENE_FILE_NAME).is_file():
        scene = (run_dir / SCENE_FILE_NAME).read_text(encoding="utf-8")
    out: dict[str, Any] = {"attrs": attrs, "scene": scene if scene is not None else "",
                           "roles": [], "missing_roles": []}
    for role, filename in links.items():
        p = Path(filename)
        target = p if p.is_absolute() else run_dir / p
        if not target.is_file():
            log.warning("run %s: file of role '%s' not found: %s", run_dir, role, target)
            out["missing_roles"].append(role)
            continue
        out[role] = read_results(target)
        out["roles"].append(role)
    return out


def run_outcome(run: Mapping[str, Any]) -> dict[str, Any]:
    """How a run read by :func:`read_run` ended, for its summary: never "ok" unless every process is.

    ``run_status``: run.h5's ``status`` (``ok``, ``error``, ``interrupted``), but ``error`` if a
    process file does not say ``ok`` or is missing, and for run.h5's ``running`` (written at the
    start): ``interrupted`` once every process file has its status (the launcher died first),
    else ``running``. ``status``: each role's file status (``incomplete`` without one).
    ``failed_role`` and ``failure`` (why); ``stopped_at_step`` / ``stopped_at_time``: the last
    step (s) every process recorded, and ``n_steps`` the run's step count, when it stopped early;
    ``errors``: each process's own error message; ``dropped_messages``: per process (and the
    launcher) the received messages that failed authentication."""
    attrs = run.get("attrs", {})
    roles = list(run.get("roles", []))
    missing = list(run.get("missing_roles", []))
    status = {r: run[r]["attrs"].get("status", "incomplete") for r in roles}
    errors = {r: run[r]["attrs"]["error"] for r in roles if run[r]["attrs"].get("error")}
    index = attrs.get("status")
    bad = [r for r in roles if status[r] != "ok"] + missing
    if index == "running":
        run_status = "running" if any(s == "incomplete" for s in status.values()) else "interrupted"
    elif bad and index in (None, "ok"):
        run_status = "error"
    else:
        run_status = index
    failed = attrs.get("failed_role") or (bad[0] if bad and run_status != "ok" else None)
    failure = attrs.get("failure")
    if failure is None and failed is not None:
        failure = errors.get(failed) or ("no file" if failed in missing else status.get(failed))
    dropped = {r: int(run[r]["attrs"]["dropped_messages"]) for r in roles if "dropped_messages" in run[r]["attrs"]}
    if "dropped_messages" in attrs:
        dropped["launcher"] = int(attrs["dropped_messages"])
    out: dict[str, Any] = {"status": status, "run_status": run_status, "failed_role": failed,
                           "failure": failure, "errors": errors, "dropped_messages": dropped}
    if run_status != "ok":
        last = []
        for r in roles:
            step, t = run[r].get("step"), run[r].get("time")
            if step is not None and len(step):
                last.append((int(step[-1]), float(t[len(step) - 1]) if t is not None and len(t) >= len(step) else None))
        if last:
            out["stopped_at_step"], out["stopped_at_time"] = min(last)
        n_steps = [run[r]["attrs"].get("n_steps") for r in roles if run[r]["attrs"].get("n_steps") is not None]
        out["n_steps"] = int(max(n_steps)) if n_steps else None
    return out
