"""Property-based fuzzing (hypothesis) of what a run takes from outside: the message decoder
(:func:`common.transport.codec.decode`), every message validator (:mod:`common.transport.protocol`)
and scene files and overrides (:mod:`common.io.scene`).

The property of each: no unhandled exception. Hostile or broken input raises the project's own
error of that layer and nothing else - :class:`CodecError` from the decoder, :class:`ProtocolError`
(or :class:`ParticipantDied` for a valid ``error``/``stop(error)``, what it reports) from the
validators, :class:`SceneError` from the scene loader - never a ``KeyError``, ``TypeError``,
``RecursionError``... And what is valid is accepted: every encodable message decodes to itself,
every message the protocol's own constructors make passes its validator, every built-in scene
loads. The inputs are those a receiver can meet: bytes (random, and valid messages with bytes
flipped, cut or inserted), and decoded values (everything msgpack gives: None, bool, 64-bit ints,
floats with NaN and inf, text, bytes, lists, maps, arrays of every dtype the codec carries, the
timestamp extension), in place of every field of every kind.

The default run is 2 900 cases (:data:`PROPERTIES`, under ~30 s on the 2-core machine),
derandomized so that CI sees the same cases every time; ``bdcouple verify fuzz``
(tests/test_verify_fuzz.py) runs the same properties with 10^5 cases and more, seeded.
"""
from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")  # the test extra: pip install -e '.[test]'
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from common.errors import BdcoupleError, CodecError, ParticipantDied, ProtocolError, SceneError  # noqa: E402
from common.io import scene as S  # noqa: E402
from common.transport import codec  # noqa: E402
from common.transport import protocol as P  # noqa: E402

# ------------------------------------------------------------------------------ values a decoder gives

DTYPES = list(codec.SUPPORTED_DTYPES.values())
floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
ints = st.integers(min_value=-(2**63), max_value=2**64 - 1)
small_ints = st.integers(min_value=-3, max_value=40)
text = st.text(max_size=24)
keys = st.sampled_from(["kind", "n", "v", "g", "role", "run_id", "bridge", "ids", "positions", "masses", "dt",
                        "dt_crit", "zone", "info", "status", "reason", "version", "dim", "n_dofs", "energy_scale",
                        "n_steps", "t", "stage", "fraction", "spacing"]) | text


def arrays(max_dims: int = 3, max_side: int = 5):
    return st.sampled_from(DTYPES).flatmap(
        lambda dt: hnp.arrays(dt, hnp.array_shapes(min_dims=0, max_dims=max_dims, min_side=0, max_side=max_side),
                              elements=hnp.from_dtype(dt, allow_nan=True, allow_infinity=True)
                              if dt.kind == "f" else None))


leaves = (st.none() | st.booleans() | ints | small_ints | floats | text | st.binary(max_size=16) | arrays()
          | st.builds(msgpack.Timestamp, st.integers(0, 2**33), st.integers(0, 999_999_999)))
#: any value a decoded message may hold, nested a few levels (deeper: :func:`deep`)
values = st.recursive(leaves, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(keys, inner, max_size=4),
                      max_leaves=12)


def deep(depth: int):
    v: object = 0
    for i in range(depth):
        v = [v] if i % 2 else {"x": v}
    return v


# ------------------------------------------------------------------------------ valid messages

@st.composite
def bridges(draw, dim=None):
    dim = dim or draw(st.sampled_from([1, 3]))
    nb = draw(st.integers(2, 6))
    pos = draw(hnp.arrays(np.float64, (nb, dim), elements=st.floats(-1, 1)))
    masses = draw(hnp.arrays(np.float64, (nb,), elements=st.floats(1e-6, 10)))
    return dim, {"ids": np.arange(nb, dtype=draw(st.sampled_from([np.int32, np.int64, np.uint32]))),
                 "positions": pos, "masses": masses, "dt_crit": draw(st.floats(1e-12, 1e-3)),
                 "spacing": draw(st.floats(1e-6, 1e-2))}


@st.composite
def valid_messages(draw):
    """(topic, sender, message) from the protocol's own constructors, for every kind."""
    kind = draw(st.sampled_from(sorted(P.SCHEMAS)))
    role = draw(st.sampled_from(P.SOLVER_ROLES))
    vec = hnp.arrays(np.float64, st.tuples(st.integers(1, 5), st.sampled_from([1, 3])), elements=st.floats(-1e3, 1e3))
    if kind == "hello":
        dim, b = draw(bridges())
        return P.to_interface(role), role, P.hello(role, "run-1", b, draw(st.integers(1, 10**6)), dim,
                                                   draw(st.floats(0, 1e6)))
    if kind == "step":
        return P.to_interface(role), role, P.step(draw(st.integers(1, 10**7)), draw(vec))
    if kind == "error":
        return P.to_interface(role), role, P.error(draw(st.text(max_size=200)))
    if kind == "setup":
        x0 = draw(st.floats(-1, 1))
        zone = (x0, x0 + draw(st.floats(1e-6, 1)))
        info = draw(st.dictionaries(st.text(max_size=8), st.floats(0, 1e6) | st.text(max_size=8), max_size=4))
        return P.to_solver(role), "interface", P.setup(draw(st.floats(1e-12, 1e-3)), draw(st.integers(1, 10**7)),
                                                       zone, info)
    if kind == "corr":
        return P.to_solver(role), "interface", P.corr(draw(st.integers(1, 10**7)), draw(vec))
    if kind == "stop":
        status = draw(st.sampled_from(["ok", "error"]))
        return P.to_solver(role), "interface", P.stop(status, draw(st.text(max_size=50)))
    who = draw(st.sampled_from(P.ROLES))
    if kind == "progress":
        n_steps = draw(st.integers(1, 10**7))
        return P.PROGRESS, who, P.progress(who, draw(st.integers(0, n_steps)), n_steps, draw(st.floats(0, 1)))
    return P.PROGRESS, who, P.setup_progress(who, draw(st.text(max_size=30)), draw(st.floats(0, 1)))


def _normalized(v):
    """What a message becomes on the wire: tuples as lists, numpy scalars as Python ones."""
    if isinstance(v, dict):
        return {k: _normalized(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_normalized(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def same(a, b) -> bool:
    """Equal values, NaN equal to NaN, arrays by dtype, shape and bits."""
    if isinstance(a, np.ndarray):
        return (isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
                and a.tobytes() == b.tobytes())
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
        return math.isnan(b)
    return type(a) is type(b) and a == b


# ------------------------------------------------------------------------------ properties
# check_* are the properties: the tests below and tests/test_verify_fuzz.py run them

def check_decode(data: bytes) -> None:
    """decode of any bytes: a dict of values the codec carries, or CodecError."""
    try:
        msg = codec.decode(data)
    except CodecError:
        return
    assert isinstance(msg, dict) and all(isinstance(k, str) for k in msg)
    check_receive(msg, "dem", P.to_interface("dem"))  # a decoded map is what the receivers validate next


def check_receive(msg, sender: str, topic: str | None) -> None:
    """What a receiver does with a decoded message: validate against the topic, then expect() its
    kinds and check_vector() a step's or corr's vector. Only ProtocolError, or ParticipantDied for
    a valid error report, may come out."""
    try:
        P.validate(msg, sender, topic=topic, run_id="run-1")
        kind = msg["kind"]
        P.expect(msg, (kind,), sender, run_id="run-1")
        if kind in ("step", "corr"):
            key = "v" if kind == "step" else "g"
            P.check_vector(msg, key, msg["n"], msg[key].shape, sender)
    except (ProtocolError, ParticipantDied) as exc:
        assert str(exc) and len(str(exc)) < 20_000  # a message a log can take
        return


def check_mutated(message: dict, edits: list) -> None:
    """A valid message's bytes flipped, cut, inserted or deleted: decoded and received, or refused."""
    data = bytearray(codec.encode(message))
    for op, pos, byte in edits:
        i = pos % (len(data) + 1)
        if op == "flip" and data:
            data[i % len(data)] ^= byte or 1
        elif op == "insert":
            data[i:i] = bytes([byte])
        elif op == "delete" and data:
            del data[i % len(data)]
        else:
            del data[i:]
    check_decode(bytes(data))


def check_roundtrip(msg: dict) -> None:
    """Every message of supported values decodes to itself (or is refused whole by encode)."""
    try:
        data = codec.encode(msg)
    except CodecError:
        return
    assert same(_normalized(msg), codec.decode(data))


def check_field_replaced(base: tuple, field: str, value, drop: bool) -> None:
    """A valid message with one field replaced by any decoded value (or dropped), received."""
    topic, sender, msg = base
    msg = dict(_normalized(msg))
    if drop:
        msg.pop(field, None)
    else:
        msg[field] = value
    check_receive(msg, sender, topic)
    check_receive(msg, sender, None)


def check_bridge_replaced(base: tuple, field: str, value) -> None:
    topic, sender, msg = base
    if msg["kind"] != "hello":
        return
    msg = dict(msg)
    msg["bridge"] = {**msg["bridge"], field: value}
    check_receive(msg, sender, topic)


def check_vector_shapes(n: int, shape: tuple, arr) -> None:
    """check_vector against any handshake shape and step: ProtocolError, ParticipantDied (non-finite)."""
    try:
        P.check_vector({"kind": "step", "n": 1, "v": arr}, "v", n, shape, "dem")
    except (ProtocolError, ParticipantDied):
        return


def _scene_outcome(call) -> None:
    try:
        sc = call()
    except SceneError as exc:
        assert str(exc) and len(str(exc)) < 50_000
        return
    assert sc.name and sc.model in ("coupled", "dem", "cnem")


def check_scene_text(text: str) -> None:
    """Any text as a scene file: a Scene or SceneError."""
    _scene_outcome(lambda: S.loads_scene(text))


def check_scene_raw(base: str, path: list, value) -> None:
    """A built-in scene with one key (existing or not, at any depth) set to any TOML value, written
    as TOML and loaded (a value TOML cannot hold - a date - is a SceneError of the writer)."""
    import tomllib

    raw = tomllib.loads(S.builtin_scene_text(base))
    node = raw
    for k in path[:-1]:
        nxt = node.get(k)
        if not isinstance(nxt, dict):
            nxt = node[k] = {}
        node = nxt
    node[path[-1]] = value

    def load():
        return S.loads_scene(S.dumps_toml(raw))
    _scene_outcome(load)


def check_override(base: str, items: list[str]) -> None:
    """``bdcouple run BASE --set ITEM ...`` with any items: a Scene or SceneError."""
    _scene_outcome(lambda: S.load_scene(base, items))


# ------------------------------------------------------------------------------ strategies of the properties

edits = st.lists(st.tuples(st.sampled_from(["flip", "insert", "delete", "cut"]), st.integers(0, 4096),
                           st.integers(0, 255)), min_size=1, max_size=6)
raw_bytes = (st.binary(max_size=256)
             | st.builds(lambda v: msgpack.packb(v, use_bin_type=True, datetime=False),
                         st.recursive(st.none() | st.booleans() | ints | floats | text | st.binary(max_size=8)
                                      | st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=24))
                                      | st.builds(msgpack.Timestamp, st.integers(0, 2**34), st.integers(0, 10**9 - 1)),
                                      lambda inner: st.lists(inner, max_size=4)
                                      | st.dictionaries(ints | text | st.booleans(), inner, max_size=4),
                                      max_leaves=10))
             | st.integers(1, 600).map(lambda d: msgpack.packb(deep(d)))
             # an extension of a reserved (negative) code, as raw ext 8 bytes: length, code, data
             | st.builds(lambda c, d: b"\x81\xa1x\xc7" + bytes([len(d), c % 256]) + d, st.integers(-128, -1),
                         st.binary(max_size=16)))
#: maps of a known kind mostly (so that the validators look further than the kind), of any other sometimes
messages = st.tuples(st.dictionaries(keys, values, max_size=6), st.sampled_from(sorted(P.SCHEMAS)) | values).map(
    lambda dk: dk[0] | {"kind": dk[1]})
SCENES = sorted(S.builtin_scenes())
toml_values = st.recursive(
    st.booleans() | st.integers(-(2**63), 2**63 - 1) | floats
    | st.sampled_from(["30 mm", "1 us", "2 GPa", "0.3", "-5 mm", "1e300 m", "auto", "coupled", "dem", "cnem",
                       "packet", "step", "x", "", "nan mm", "inf s", "1 kg", "5 m/s", "3 N"]) | text,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(text | st.sampled_from(["x", "name", "model"]),
                                                                inner, max_size=3),
    max_leaves=6)


@st.composite
def scene_paths(draw):
    """A key path into a built-in scene: mostly an existing key (the schema's), sometimes a new one."""
    import tomllib

    base = draw(st.sampled_from(SCENES))
    raw = tomllib.loads(S.builtin_scene_text(base))
    paths = [[k] for k in raw] + [[k, kk] for k, v in raw.items() if isinstance(v, dict) for kk in v]
    path = draw(st.sampled_from(paths) | st.lists(st.sampled_from([*raw, "x", "geometry", "length"]) | text,
                                                  min_size=1, max_size=3))
    return base, path


override_items = st.lists(
    st.one_of(
        st.builds(lambda p, v: f"{p}={v}", st.sampled_from(
            ["model", "name", "time.duration", "time.dt", "geometry.length", "load.kind", "load.magnitude",
             "outputs.dir", "outputs.checkpoint_interval", "regions.dem", "transport.timeout", "coupling.alpha",
             "dem.engine", "check.plausibility", "x.y.z", "geometry"]),
            st.sampled_from(["1", "0", "-1", "1e300", "nan", "inf", "true", "\"30 mm\"", "30mm", "[1, 2]",
                             "{a = 1}", "\"\"", "auto", "1979-05-27", "\"\\u0000\""]) | text),
        text),
    min_size=1, max_size=3)


def check_valid(base: tuple) -> None:
    """A message the protocol's constructors make, through the wire, passes its validator; a valid
    ``error`` is the sender's failure (ParticipantDied), any other is returned as it is."""
    topic, sender, msg = base
    wire = codec.decode(codec.encode(msg))
    assert P.validate(wire, sender, topic=topic, run_id="run-1") is wire
    if msg["kind"] == "error":  # a valid report of the sender's failure (a stop(error) expected is returned)
        with pytest.raises(ParticipantDied):
            P.expect(wire, (msg["kind"],), sender, run_id="run-1")
    else:
        assert P.expect(wire, (msg["kind"],), sender, run_id="run-1") is wire


field_names = st.sampled_from(sorted({f for schema in P.SCHEMAS.values() for f in schema} | {"kind"}))
scene_texts = st.text(max_size=400) | st.sampled_from(SCENES).map(S.builtin_scene_text).flatmap(
    lambda t: st.tuples(st.integers(0, len(t)), st.integers(0, 40), st.text(max_size=20)).map(
        lambda cut: t[:cut[0]] + cut[2] + t[cut[0] + cut[1]:]))  # a built-in scene with a piece replaced


def _own_fields(base):
    """A field of the message's own kind (or its kind) mostly, else any field of the protocol."""
    own = ["kind", *P.SCHEMAS[base[2]["kind"]]]
    return st.tuples(st.just(base), st.sampled_from(own) | field_names, values, st.booleans())


def _field(case):
    check_field_replaced(*case)


def _any_map(msg, sender, topic):
    check_receive(msg, sender or "?", topic)


#: name -> (property, strategies of its arguments, cases in the default run); the tests below and
#: tests/test_verify_fuzz.py run these (2 900 cases here)
PROPERTIES = {
    "decode-bytes": (check_decode, (raw_bytes,), 500),
    "decode-damaged": (lambda base, ed: check_mutated(base[2], ed), (valid_messages(), edits), 400),
    "roundtrip": (check_roundtrip, (messages,), 150),
    "valid-accepted": (check_valid, (valid_messages(),), 200),
    "field-replaced": (_field, (valid_messages().flatmap(_own_fields),), 300),
    "bridge-replaced": (check_bridge_replaced, (valid_messages(), st.sampled_from(
        ["ids", "positions", "masses", "dt_crit", "spacing"]), values), 250),
    "any-map": (_any_map, (messages, st.sampled_from([None, *P.ROLES]), st.sampled_from(
        [None, P.PROGRESS, P.to_interface("dem"), P.to_solver("cnem")])), 150),
    "check-vector": (check_vector_shapes, (st.integers(-5, 10), st.tuples(st.integers(0, 6), st.integers(0, 4)),
                                           arrays(max_dims=3)), 200),
    "scene-text": (check_scene_text, (scene_texts,), 200),
    "scene-key": (lambda where, value: check_scene_raw(where[0], where[1], value), (scene_paths(), toml_values), 250),
    "override": (check_override, (st.sampled_from(SCENES), override_items), 300),
}


def run_property(name: str, n: int, seed: int | None = None) -> None:
    """Run property ``name`` on ``n`` cases: derandomized (the same cases on every CI run), or the
    cases of ``seed``; no example database, no deadline (a loaded 2-core machine must not turn a
    slow case into a failure)."""
    check, strategies, _ = PROPERTIES[name]
    test = given(*strategies)(check)
    if seed is not None:
        test = hypothesis.seed(seed)(test)
    settings(max_examples=n, derandomize=seed is None, database=None, deadline=None,
             suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                    HealthCheck.filter_too_much])(test)()


# ------------------------------------------------------------------------------ the tests


@pytest.mark.parametrize("name", sorted(PROPERTIES))
def test_property(name):
    run_property(name, PROPERTIES[name][2])


def test_a_deeply_nested_message_is_refused_without_recursion():
    for depth in (4, 100, 1000, 100_000):
        msg = {"kind": "hello", "bridge": deep(depth)}
        with pytest.raises(ProtocolError, match="nested deeper"):
            P.validate(msg, "dem")


def test_load_kind_auto_is_a_scene_error():
    """Found by ``bdcouple verify fuzz`` (override, seed 0): load.kind = "auto" was kept as None and
    raised KeyError; a choice field refuses "auto" like any other value."""
    with pytest.raises(SceneError):
        S.load_scene("chain1d-reflection", ["load.kind=auto"])


def test_a_unit_power_that_overflows_is_a_scene_error():
    """Found by ``bdcouple verify fuzz`` (scene text, seed 0): "72.5 GPa2200" overflowed in the unit
    parser; a unit power beyond MAX_UNIT_POWER is not a unit."""
    with pytest.raises(SceneError):
        S.load_scene("chain1d-step", ['material.E="72.5 GPa2200"'])


@pytest.mark.parametrize("name", SCENES)
def test_every_builtin_scene_loads(name):
    """The other side of the scene properties: what is valid is accepted (no SceneError for all)."""
    sc = S.load_scene(name)
    assert sc.name == name


def test_the_project_errors_are_what_the_properties_allow():
    """CodecError, ProtocolError and ParticipantDied are transport errors, SceneError a scene's: all
    BdcoupleErrors, which the CLI maps to their exit codes (never a traceback)."""
    for cls in (CodecError, ProtocolError, ParticipantDied, SceneError):
        assert issubclass(cls, BdcoupleError)
