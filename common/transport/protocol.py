"""The bdcouple coupling protocol, version 3 (the spec is docs/protocol.md; versions 1 and 2 are still spoken).

Key expressions are ``bdcouple/<run_id>/<topic>``:

- ``alive/<role>``         liveliness token of each participant
- ``to_interface/<role>``  solver -> interface: hello, step, error
- ``to_solver/<role>``     interface -> solver: setup, corr, stop
- ``progress``             the leading process -> launcher: step counter; any process -> launcher:
                           a long set-up stage (``setup_progress``: a cold packing)

This module builds and checks the messages; it does not send anything.
"""
from __future__ import annotations

import numpy as np

from common.errors import ParticipantDied, ProtocolError

PROTOCOL_VERSION = 3
#: versions this build accepts in a hello, and answers in its own: 2 adds the optional ``bridge.weights``,
#: 3 the ``zones`` of a setup (several bridging zones; a zone with the DEM before it)
SUPPORTED_VERSIONS = (1, 2, 3)
#: the first version that knows several zones: an older solver is refused a scene that has them
ZONES_VERSION = 3
SOLVER_ROLES = ("dem", "cnem")
ROLES = SOLVER_ROLES + ("interface",)


def to_interface(role: str) -> str:
    return f"to_interface/{role}"


def to_solver(role: str) -> str:
    return f"to_solver/{role}"


PROGRESS = "progress"


# ---------------------------------------------------------------- solver -> interface
def hello(role: str, run_id: str, bridge: dict, n_dofs: int, dim: int, energy_scale: float = 0.0) -> dict:
    """Handshake: protocol version, role, run id and the bridging-zone description.

    ``bridge`` holds ``ids`` (nb,) int64, ``positions`` (nb, dim) float64 m,
    ``masses`` (nb,) float64 kg (weighted), ``dt_crit`` float s and (version 2, optional)
    ``weights`` (nb,) float64, the weight each bridge dof carries, which the interface checks
    against the scene's weight law. ``energy_scale`` (J) is the energy the model can be expected
    to hold (for blow-up detection).
    """
    return {"kind": "hello", "version": PROTOCOL_VERSION, "role": role, "run_id": run_id,
            "n_dofs": int(n_dofs), "dim": int(dim), "energy_scale": float(energy_scale), "bridge": bridge}


def step(n: int, v: np.ndarray) -> dict:
    """Step n (1-based): predicted velocities v* of the bridge dofs, (nb, dim) float64 m/s."""
    return {"kind": "step", "n": int(n), "v": np.ascontiguousarray(v, dtype=np.float64)}


def error(reason: str) -> dict:
    """A participant gives up; the reason is shown to the user."""
    return {"kind": "error", "reason": str(reason)}


# ---------------------------------------------------------------- interface -> solver
def setup(dt: float, n_steps: int, zone: tuple[float, float], info: dict | None = None,
          version: int = PROTOCOL_VERSION, zones: list | None = None) -> dict:
    """Handshake answer: the agreed time step (s), the step count and the bridging zone (m), in the
    version the solver's hello spoke (a version-1 adapter gets a version-1 setup). Version 3 adds
    ``zones``: every zone as [b0, b1, dem_side] (dem_side +1: the DEM beyond b1, -1: before b0);
    ``zone`` is then the first of them."""
    msg = {"kind": "setup", "version": int(version), "dt": float(dt), "n_steps": int(n_steps),
           "zone": [float(zone[0]), float(zone[1])], "info": info or {}}
    if version >= ZONES_VERSION:
        zs = zones if zones is not None else [[zone[0], zone[1], 1]]
        msg["zones"] = [[float(z[0]), float(z[1]), int(z[2])] for z in zs]
    return msg


def setup_for(dt: float, n_steps: int, zones, info: dict, version: int, role: str) -> dict:
    """The setup of a scene's ``zones`` (:class:`common.numerics.weights.Zone`) for a solver that spoke
    ``version``; ProtocolError when that version cannot describe them (several zones, or a zone with
    the DEM before it, need version 3)."""
    check_zones_version(zones, version, role)
    return setup(dt, n_steps, zones[0].extent, info, version=version,
                 zones=[[z.b0, z.b1, z.dem_side] for z in zones])


def check_zones_version(zones, version: int, role: str) -> None:
    """ProtocolError when a solver speaking ``version`` cannot be told the scene's zones."""
    classic = len(zones) == 1 and zones[0].dem_side > 0
    if version < ZONES_VERSION and not classic:
        raise ProtocolError(f"{role} speaks protocol version {version}, which knows one bridging zone with the DEM "
                            f"beyond it; this scene has " + ", ".join(f"[{z.b0:g}, {z.b1:g}] m (DEM "
                                                                       f"{'beyond' if z.dem_side > 0 else 'before'})"
                                                                       for z in zones)
                            + f": version {ZONES_VERSION} is needed")


def corr(n: int, g: np.ndarray) -> dict:
    """Step n: coupling accelerations of the bridge dofs, (nb, dim) float64 m/s^2."""
    return {"kind": "corr", "n": int(n), "g": np.ascontiguousarray(g, dtype=np.float64)}


def stop(status: str, reason: str = "") -> dict:
    """End of run: ``status`` is ``ok`` (normal end) or ``error`` (with a reason)."""
    return {"kind": "stop", "status": status, "reason": reason}


def progress(role: str, n: int, n_steps: int, t: float) -> dict:
    return {"kind": "progress", "role": role, "n": int(n), "n_steps": int(n_steps), "t": float(t)}


def setup_progress(role: str, stage: str, fraction: float) -> dict:
    """A set-up stage of ``role`` (``packing 13845 spheres``) is ``fraction`` (0..1) done."""
    return {"kind": "setup_progress", "role": role, "stage": str(stage), "fraction": float(fraction)}


# ---------------------------------------------------------------- schema
#: Deepest nesting of containers in a valid message (hello: msg -> bridge -> array; setup: msg -> info/zone).
MAX_DEPTH = 3
MAX_TEXT = 10_000  # characters of a reason or stage name

#: kinds each topic may carry
TOPIC_KINDS = {"to_interface": ("hello", "step", "error"), "to_solver": ("setup", "corr", "stop"),
               PROGRESS: ("progress", "setup_progress")}


def _int(v, lo=None):
    if type(v) is not int:  # bool is an int in Python: refused
        return f"an int, got {type(v).__name__}"
    if lo is not None and v < lo:
        return f"an int >= {lo}, got {v}"
    return None


def _num(v, lo=None, hi=None, strict=False):
    if type(v) not in (int, float):
        return f"a number, got {type(v).__name__}"
    if not np.isfinite(v):
        return f"a finite number, got {v!r}"
    if lo is not None and (v <= lo if strict else v < lo):
        return f"a number {'>' if strict else '>='} {lo}, got {v!r}"
    if hi is not None and v > hi:
        return f"a number <= {hi}, got {v!r}"
    return None


def _text(v):
    if not isinstance(v, str):
        return f"a str, got {type(v).__name__}"
    return f"at most {MAX_TEXT} characters, got {len(v)}" if len(v) > MAX_TEXT else None


def _one_of(*allowed):
    return lambda v: None if isinstance(v, str) and v in allowed else f"one of {', '.join(allowed)}, got {v!r}"


def _array(v, kinds: str, ndim: int, finite: bool = True, positive: bool = False):
    if not isinstance(v, np.ndarray):
        return f"an array, got {type(v).__name__}"
    if v.dtype.kind not in kinds or v.ndim != ndim:
        return f"a {ndim}-d array of kind {kinds!r}, got {v.dtype} of shape {v.shape}"
    if finite and v.dtype.kind == "f" and not np.all(np.isfinite(v)):
        return "finite values"
    if positive and not np.all(v > 0):
        return "positive values"
    return None


def _bridge(b, msg):
    if not isinstance(b, dict):
        return f"a map, got {type(b).__name__}"
    checks = {"ids": lambda v: _array(v, "iu", 1), "positions": lambda v: _array(v, "f", 2),
              "masses": lambda v: _array(v, "f", 1, positive=True), "dt_crit": lambda v: _num(v, 0, strict=True)}
    for key, check in checks.items():
        if key not in b:
            return f"a map with '{key}'"
        why = check(b[key])
        if why:
            return f"'{key}' {why}"
    if "spacing" in b and _num(b["spacing"], 0, strict=True):
        return f"'spacing' {_num(b['spacing'], 0, strict=True)}"
    if "weights" in b:
        why = _array(b["weights"], "f", 1)
        if why:
            return f"'weights' {why}"
        if b["weights"].shape != b["ids"].shape or not np.all((b["weights"] >= 0) & (b["weights"] <= 1)):
            return f"'weights' (nb,) in [0, 1], got shape {b['weights'].shape}"
    nb, dim = b["ids"].shape[0], msg.get("dim")
    if b["positions"].shape != (nb, dim) or b["masses"].shape != (nb,):
        return (f"ids (nb,), positions (nb, dim = {dim}), masses (nb,): got {b['ids'].shape}, "
                f"{b['positions'].shape}, {b['masses'].shape}")
    return None


def _zone(z):
    if not isinstance(z, list) or len(z) != 2 or any(_num(x) for x in z) or not z[0] < z[1]:
        return f"[x0, x1] with x0 < x1, finite, got {z!r}"
    return None


def _zones(zs):
    if not isinstance(zs, list) or not 1 <= len(zs) <= 1000:
        return f"a list of 1 to 1000 zones, got {type(zs).__name__}"
    for z in zs:
        if (not isinstance(z, list) or len(z) != 3 or _zone(z[:2]) or type(z[2]) is not int
                or z[2] not in (-1, 1)):
            return f"[b0, b1, dem_side] with b0 < b1 finite and dem_side -1 or 1, got {str(z)[:80]}"
    return None


def _info(d):
    if not isinstance(d, dict):
        return f"a map, got {type(d).__name__}"
    bad = [k for k, v in d.items() if _num(v) and _text(v)]
    if bad:
        return f"numbers or text only (not {', '.join(bad)[:200]})"
    return f"a map whose 'energy_scale' is {_num(d['energy_scale'], 0)}" if "energy_scale" in d and _num(
        d["energy_scale"], 0) else None


def _vector(v):
    if not isinstance(v, np.ndarray) or v.dtype != np.float64 or v.ndim != 2:
        return (f"a (nb, dim) float64 array, got {getattr(v, 'dtype', type(v).__name__)} of shape "
                f"{getattr(v, 'shape', None)}")
    return None  # shape against the handshake and finiteness: check_vector (non-finite is a blow-up)


#: field -> check (None when valid, else what was expected) for each kind; extra fields are ignored
SCHEMAS = {
    "hello": {"version": _int, "role": _one_of(*SOLVER_ROLES), "run_id": _text, "n_dofs": lambda v: _int(v, 1),
              "dim": lambda v: None if type(v) is int and v in (1, 3) else f"1 or 3, got {v!r}",
              "energy_scale": lambda v: _num(v, 0), "bridge": None},
    "setup": {"version": _int, "dt": lambda v: _num(v, 0, strict=True), "n_steps": lambda v: _int(v, 1),
              "zone": _zone, "info": _info},
    "step": {"n": lambda v: _int(v, 1), "v": _vector},
    "corr": {"n": lambda v: _int(v, 1), "g": _vector},
    "stop": {"status": _one_of("ok", "error"), "reason": _text},
    "error": {"reason": _text},
    "progress": {"role": _one_of(*ROLES), "n": lambda v: _int(v, 0), "n_steps": lambda v: _int(v, 1),
                 "t": _num},
    "setup_progress": {"role": _one_of(*ROLES), "stage": _text, "fraction": lambda v: _num(v, 0, 1)},
}


def _depth(obj, limit: int) -> bool:
    """Whether ``obj`` nests containers deeper than ``limit`` (iterative: no recursion on hostile input)."""
    stack = [(obj, 0)]
    while stack:
        o, d = stack.pop()
        if isinstance(o, dict):
            items = o.values()
        elif isinstance(o, list):
            items = o
        else:
            continue
        if d >= limit:
            return True
        stack.extend((v, d + 1) for v in items if isinstance(v, (dict, list)))
    return False


def validate(msg, sender: str, topic: str | None = None, run_id: str | None = None) -> dict:
    """``msg`` if it is a valid message of the protocol from ``sender``, else ProtocolError naming
    the sender, the kind and what is wrong: a map of a known kind (one ``topic`` carries, if
    given), nested at most :data:`MAX_DEPTH` deep, every field of its kind present with its type,
    dtype, number of dimensions, range and finite values; a hello's role must be ``sender`` and
    its run id ``run_id``. Shapes against the handshake and step numbers: :func:`check_vector`."""
    if not isinstance(msg, dict):
        raise ProtocolError(f"invalid message from {sender}: a map, got {type(msg).__name__}")
    kind = msg.get("kind")
    if not isinstance(kind, str) or kind not in SCHEMAS:
        raise ProtocolError(f"invalid message from {sender}: unknown kind {str(kind)[:80]!r}")
    allowed = TOPIC_KINDS.get(topic.split("/")[0]) if topic else None
    if allowed is not None and kind not in allowed:
        raise ProtocolError(f"invalid message from {sender}: a '{kind}' on {topic}, which carries "
                            f"{', '.join(allowed)} only")
    if _depth(msg, MAX_DEPTH):
        raise ProtocolError(f"invalid '{kind}' from {sender}: nested deeper than {MAX_DEPTH} levels")
    for field, check in SCHEMAS[kind].items():
        if field not in msg:
            raise ProtocolError(f"invalid '{kind}' from {sender}: no '{field}'")
        why = _bridge(msg[field], msg) if field == "bridge" else check(msg[field])
        if why:
            raise ProtocolError(f"invalid '{kind}' from {sender}: '{field}' must be {why}")
    if kind == "setup" and "zones" in msg and (why := _zones(msg["zones"])):  # version 3, optional before
        raise ProtocolError(f"invalid 'setup' from {sender}: 'zones' must be {why}")
    if kind == "hello":
        if msg["role"] != sender:
            raise ProtocolError(f"invalid 'hello' from {sender}: it says it is {msg['role']!r}")
        if run_id is not None and msg["run_id"] != run_id:
            raise ProtocolError(f"invalid 'hello' from {sender}: run id {msg['run_id'][:80]!r}, this run is {run_id!r}")
    return msg


# ---------------------------------------------------------------- checks
def expect(msg: dict, kinds: tuple[str, ...], sender: str, run_id: str | None = None) -> dict:
    """Return ``msg`` if it is valid (:func:`validate`) and its kind is one of ``kinds``; an ``error``
    message raises ParticipantDied(sender)."""
    validate(msg, sender, run_id=run_id)
    kind = msg.get("kind")
    if kind == "error":
        raise ParticipantDied(sender, msg.get("reason", "error"))
    if kind == "stop" and "stop" not in kinds:
        if msg.get("status") == "error":
            raise ParticipantDied(sender, msg.get("reason", "stopped with an error"))
        raise ProtocolError(f"{sender} stopped the run early: {msg.get('reason', '')}")
    if kind not in kinds:
        raise ProtocolError(f"expected {'/'.join(kinds)} from {sender}, got {kind!r}")
    if kind in ("hello", "setup") and msg.get("version") not in SUPPORTED_VERSIONS:
        raise ProtocolError(f"{sender} speaks protocol version {msg.get('version')!r}, this build speaks "
                            f"{', '.join(map(str, SUPPORTED_VERSIONS))}")
    return msg


def check_vector(msg: dict, key: str, n: int, shape: tuple[int, int], sender: str) -> np.ndarray:
    """The array ``msg[key]`` of step ``n`` with the expected shape, dtype float64 and finite values."""
    if msg.get("n") != n:
        raise ProtocolError(f"{sender} sent step {msg.get('n')!r}, expected {n}")
    a = msg.get(key)
    if not isinstance(a, np.ndarray) or a.shape != shape or a.dtype != np.float64:
        raise ProtocolError(f"{sender} sent '{key}' of shape {getattr(a, 'shape', None)} "
                            f"({getattr(a, 'dtype', type(a).__name__)}), expected {shape} float64")
    if not np.all(np.isfinite(a)):
        raise ParticipantDied(sender, f"non-finite '{key}' at step {n} (the solver blew up)")
    return a
