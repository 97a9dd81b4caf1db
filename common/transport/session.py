"""Zenoh session of one participant of one coupling run.

This is the ONLY module of bdcouple that imports :mod:`zenoh`; everything
else talks to the other processes through :class:`Transport`.

Key space of a run (``run_id`` and ``role`` are single key chunks)::

    bdcouple/<run_id>/<topic>           messages (msgpack, see codec.py)
    bdcouple/<run_id>/alive/<role>      liveliness token of each participant

Zenoh configuration (:func:`_zenoh_config`) and why:

* ``mode: peer`` with exactly the given ``listen`` / ``connect`` endpoints,
  multicast scouting off (no traffic outside the configured endpoints, no
  cross-talk between runs on one host), gossip on: peers do not relay, so
  every pair that exchanges messages needs a direct link, a peer can only be
  dialed if it listens, and gossip links two peers that connect to a third.
* ``mode: client`` instead (:mod:`common.transport.links`, ``--mode client``): no listen
  endpoint, connect to a router (:class:`Router`, ``bdcouple router``) that routes every message
  and token; ``open()`` waits up to ``Links.connect_timeout`` for it and then fails naming it.
  A peer that only connects to a router is never reached (the router does not relay between
  peers and there is nothing to dial), so the router topology takes clients.
* TLS (``Links.tls_*``, a ``bdcouple certs`` folder): ``transport.link.tls`` with the CA, the
  process's certificate and key as listener and dialer, ``enable_mtls`` for mutual TLS and the
  dialed name checked; every endpoint ``tls/``. A client's password: ``transport.auth.usrpwd``;
  a router's dictionary: ``usrpwd.dictionary_file``. Zenoh's warnings then go to stderr (how a
  refused peer shows); zenoh's error texts, which may quote the configuration, are not shown.
* ``connect.exit_on_failure: false``, ``connect.timeout_ms: -1`` and a fast
  ``connect.retry`` (50 ms doubling up to 500 ms): the processes start in any
  order; ``open()`` returns without the peer and keeps dialing in the
  background, so the Transport's timeout is enforced where it is observable:
  :meth:`Transport.wait_for` raises TransportTimeout naming the roles that
  never appeared.
* ``listen.exit_on_failure: true``, ``listen.timeout_ms: 0``: a port that
  cannot be bound is a configuration error, reported at once.
* ``transport.link.tx.lease: 3000`` ms, ``keep_alive: 4``: a killed peer is
  seen at once (the kernel closes its socket); the lease bounds the detection
  of one that is alive but silent (stopped, swapped out, unplugged). It is the
  lease each side announces, so every participant uses this module's.
* shared memory left at its default (used for messages > 3 kB between
  processes of one host).
* publishers: RELIABLE + CongestionControl.BLOCK, so nothing is ever
  dropped; the receiving side never applies back-pressure because its
  FifoChannel is effectively unbounded (see _FIFO_CAPACITY).

Receiving: the blocking ``Handler.recv()`` of a FifoChannel is the fastest of
the mechanisms tried and sleeps in the kernel, but it has no timeout.
:class:`Transport` therefore blocks in it and gets woken by an empty sample
it puts to itself (``Locality.SESSION_LOCAL``) from a small "waker" thread
when the recv deadline passes or a watched participant dies; a real message
is never empty (a msgpack map is >= 1 byte). The measurements behind these
choices and the round trip end to end: docs/studies.md section 7.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import secrets
import socket
import struct
import threading
import time
import weakref
from collections.abc import Sequence
from typing import Any

import zenoh
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

from common.errors import CodecError, ParticipantDied, TransportError, TransportTimeout
from common.transport import codec
from common.transport import links as _links
from common.transport.links import Links

__all__ = ["Transport", "Router", "router_config", "free_tcp_port", "local_endpoint", "KEY_PREFIX", "wake_all"]

# signed envelope: msgpack payload | sequence number (u64 LE) | sender nonce (8 bytes) | GMAC tag (16 bytes):
# AES-256-GCM over nothing, its associated data the key expression, the payload and the trailer, its 12-byte
# nonce the sender nonce and the sequence number's low 4 bytes (unique per sender for 2^32 messages)
_SEQ = struct.Struct("<Q")
_NONCE_BYTES = 8
_TAG_BYTES = 16
_MAX_SEQ = 2**32 - 1
_TRAILER = _SEQ.size + _NONCE_BYTES + _TAG_BYTES
_DROP_LOG_LIMIT = 5  # dropped messages logged one by one; the rest only counted

log = logging.getLogger(__name__)

#: First chunk of every key bdcouple uses.
KEY_PREFIX = "bdcouple"

# Capacity of each subscriber's FifoChannel.  Nothing is preallocated (checked:
# +128 kB RSS for 2**30), so this is "unbounded" in practice; a bounded queue
# would block zenoh's receive thread when full and could deadlock two
# participants that both publish with CongestionControl.BLOCK.
_FIFO_CAPACITY = 1 << 30

# Period of the waker thread: deadlines of blocked recv() calls are checked
# this often, so a timeout fires at most ~0.1 s late.  recv() calls with a
# shorter timeout notify the waker so those stay accurate too.
_TICK = 0.1

# Longest single Condition wait of wait_for() before it re-checks its state.
_WAIT_SLICE = 0.25

# Connect retry schedule (ms): first retry after 50 ms, doubling up to 500 ms,
# so a peer that comes up late is joined at most ~0.5 s after it listens;
# failed dials on loopback cost microseconds (immediate RST).
_RETRY_INIT_MS = 50
_RETRY_MAX_MS = 500

# Link lease (ms) and keep-alives per lease; see the module docstring.
_LEASE_MS = 3000
_KEEP_ALIVE = 4

# Longest handshake of one dial (ms; zenoh's default is 10 000).  A stopped (SIGSTOP) listener
# still accepts TCP connections in the kernel, so a re-dial to it waits for this timeout, and
# ``session.close()`` waits for the dial in progress: measured 10.0 s with the default, 1.0 s with
# 1000 (tests/test_faults.py).  A loopback handshake takes milliseconds; a dial that times out is
# simply retried.
_OPEN_TIMEOUT_MS = 1000

# Characters that must not appear in run ids / roles / topics: zenoh wildcards
# and reserved characters (a '/' is allowed in topics only).
_FORBIDDEN = frozenset("*$?#@ \t\n")


_OPEN: "weakref.WeakSet[Transport]" = weakref.WeakSet()  # the process's open transports, for wake_all()


def wake_all() -> None:
    """Wake the blocked receives of every open Transport of this process (see :meth:`Transport.wake`)."""
    for tr in list(_OPEN):
        tr.wake()


def free_tcp_port(exclude=()) -> int:
    """Return a TCP port that was free on 127.0.0.1 a moment ago and is not in ``exclude``.

    Binds port 0 and closes the socket, so another process could grab the
    port before it is used; good enough for tests and local runs. ``exclude``:
    ports already handed out and not bound yet (the OS may return a closed
    port again: the launcher's own port once equalled its leader's, which then
    could not listen).
    """
    held = []
    try:
        while True:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            held.append(s)  # kept bound while looking, so the OS hands out another one
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
            if port not in exclude:
                return port
    finally:
        for s in held:
            s.close()


def local_endpoint(port: int) -> str:
    """Zenoh endpoint string of a TCP port on the loopback interface."""
    return f"tcp/127.0.0.1:{int(port)}"


def _check_name(what: str, value: str, allow_slash: bool) -> None:
    """Raise TransportError unless ``value`` is usable inside a key expression.

    Run ids and roles are single key chunks (no '/'); topics may have several
    chunks ("step/x") but no empty one.  Wildcards and zenoh's reserved
    characters are refused so a name can never match another run's keys.
    """
    if not isinstance(value, str) or not value:
        raise TransportError(f"{what} must be a non-empty str, got {value!r}")
    bad = sorted(_FORBIDDEN.intersection(value))
    if not allow_slash and "/" in value:
        bad.append("/")
    if bad or "" in value.split("/"):
        raise TransportError(
            f"{what} {value!r} is not a valid key part: "
            + (f"forbidden characters {''.join(bad)!r}" if bad else "empty chunk between '/'")
        )


def _link_settings() -> dict[str, Any]:
    """The link settings every session of a run shares, routers included (lease: module docstring)."""
    return {
        "scouting": {
            "multicast": {"enabled": False},
            "gossip": {"enabled": True},
        },
        "transport": {
            "link": {"tx": {"lease": _LEASE_MS, "keep_alive": _KEEP_ALIVE}},
            "unicast": {"open_timeout": _OPEN_TIMEOUT_MS},
        },
    }


def _zenoh_config(listen: Sequence[str], connect: Sequence[str], links: Links | None = None) -> zenoh.Config:
    """Build the zenoh Config of a participant (reasons in the module docstring).

    A client (``links.mode``) has no listen endpoint and waits for its router (``connect``) up to
    ``links.connect_timeout`` when it opens, then fails naming it; a peer keeps dialling."""
    links = links if links is not None else _links.current()
    if links.mode == "client":
        if listen:
            raise TransportError(f"a client listens on nothing (it reaches the others through its router), "
                                 f"got listen={list(listen)}")
        if not connect:
            raise TransportError("a client needs the router's endpoint to connect to")
        conf: dict[str, Any] = {
            "mode": "client",
            "connect": {
                "endpoints": list(connect),
                "timeout_ms": max(1, int(round(1000 * links.connect_timeout))),
                "exit_on_failure": True,
                "retry": {
                    "period_init_ms": _RETRY_INIT_MS,
                    "period_max_ms": _RETRY_MAX_MS,
                    "period_increase_factor": 2,
                },
            },
            **_link_settings(),
        }
    else:
        conf = {
            "mode": "peer",
            "listen": {
                "endpoints": list(listen),
                "timeout_ms": 0,
                "exit_on_failure": True,
            },
            "connect": {
                "endpoints": list(connect),
                "timeout_ms": -1,
                "exit_on_failure": False,
                "retry": {
                    "period_init_ms": _RETRY_INIT_MS,
                    "period_max_ms": _RETRY_MAX_MS,
                    "period_increase_factor": 2,
                },
            },
            **_link_settings(),
        }
    _check_schemes(list(listen) + list(connect), links.tls)
    if links.tls:
        conf["transport"]["link"]["tls"] = _tls_settings(links.tls_ca, links.tls_cert, links.tls_key, links.tls_mutual)
        _log_zenoh_warnings()
    if links.user:
        conf["transport"]["auth"] = {"usrpwd": {"user": links.user, "password": links.password}}
    try:
        return zenoh.Config.from_json5(json.dumps(conf))
    except zenoh.ZError:  # its text may quote the configuration, password included: not shown
        raise TransportError(
            f"invalid zenoh configuration (mode={links.mode}, listen={list(listen)}, connect={list(connect)})"
        ) from None


def _tls_settings(ca: str, cert: str, key: str, mutual: bool) -> dict[str, Any]:
    """Zenoh's ``transport.link.tls``: one certificate and key both as a listener (server) and, for
    mutual TLS, as a dialer (client); the peer's name checked against its certificate on connect."""
    return {"root_ca_certificate": ca, "listen_certificate": cert, "listen_private_key": key,
            "connect_certificate": cert, "connect_private_key": key, "enable_mtls": bool(mutual),
            "verify_name_on_connect": True}


def _check_schemes(endpoints: Sequence[str], tls: bool) -> None:
    """With TLS every endpoint is ``tls/...`` (no plain link by mistake); without, none is."""
    wrong = [e for e in endpoints if e.startswith("tls/") != tls]
    if wrong:
        raise TransportError(f"with TLS (transport.tls) every endpoint is tls/<host>:<port>, got {wrong}" if tls else
                             f"tls/ endpoints {wrong} need the certificates (transport.tls, --tls DIR)")


_ZENOH_LOG = False


def _log_zenoh_warnings() -> None:
    """Zenoh's own warnings to stderr (the process's log), once per process: with TLS they are how a
    refused peer shows (``invalid peer certificate: ...``). Plain text (NO_COLOR), RUST_LOG wins."""
    global _ZENOH_LOG
    if not _ZENOH_LOG:
        _ZENOH_LOG = True
        os.environ.setdefault("NO_COLOR", "1")
        zenoh.init_log_from_env_or("warn")


#: where ``bdcouple router`` listens without --config or --listen: loopback only
DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"


def router_config(path: str | None = None, listen: Sequence[str] = (), tls: dict[str, str] | None = None,
                  mutual: bool = False, users: str | None = None) -> zenoh.Config:
    """The zenoh Config of a router: the file at ``path`` (JSON5, e.g. compose/router.json5) or the
    defaults, always ``mode: router``; ``listen`` replaces the file's endpoints. Lease, keep-alive,
    open timeout and scouting are the participants' (:func:`_link_settings`) unless the file sets
    them (a different lease changes how fast a silent process is declared dead)."""
    try:
        conf = zenoh.Config.from_file(str(path)) if path else zenoh.Config.from_json5(
            json.dumps({"listen": {"endpoints": [DEFAULT_ROUTER_LISTEN]}}))
    except zenoh.ZError as exc:
        raise TransportError(f"cannot read the router configuration {path}: {exc}") from None
    try:
        conf.insert_json5("mode", '"router"')
        for key, value in _flatten(_link_settings()):
            if json.loads(conf.get_json(key)) is None:
                conf.insert_json5(key, json.dumps(value))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        conf.insert_json5("listen/exit_on_failure", "true")  # a port that cannot be bound: at once
        if tls:
            conf.insert_json5("transport/link/tls", json.dumps(_tls_settings(tls["tls_ca"], tls["tls_cert"],
                                                                             tls["tls_key"], mutual)))
        if users:
            conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users)))
        endpoints = json.loads(conf.get_json("listen/endpoints")) or []
        has_tls = json.loads(conf.get_json("transport/link/tls/root_ca_certificate")) is not None
    except zenoh.ZError as exc:
        raise TransportError(f"invalid router configuration ({path or 'defaults'}): {exc}") from None
    _check_schemes(endpoints, has_tls)
    if has_tls or users:
        _log_zenoh_warnings()
    return conf


def _flatten(tree: dict, prefix: str = ""):
    for k, v in tree.items():
        if isinstance(v, dict):
            yield from _flatten(v, f"{prefix}{k}/")
        else:
            yield f"{prefix}{k}", v


class Router:
    """A Zenoh router in this process (``bdcouple router``): routes the messages and liveliness
    tokens of the clients that connect to it. ``close()`` ends it (idempotent)."""

    def __init__(self, path: str | None = None, listen: Sequence[str] = (), tls: dict[str, str] | None = None,
                 mutual: bool = False, users: str | None = None) -> None:
        conf = router_config(path, listen, tls, mutual, users)
        self.listen = tuple(json.loads(conf.get_json("listen/endpoints")) or ())
        try:
            self._session = zenoh.open(conf)
        except zenoh.ZError as exc:  # a missing dictionary or certificate file is named in it
            raise TransportError(f"cannot start the router (listen={list(self.listen)}): {exc}") from None
        self.zid = str(self._session.zid())

    def clients(self) -> int:
        """How many sessions are linked to this router now (clients and peers)."""
        info = self._session.info
        return len(list(info.peers_zid())) + len(list(info.routers_zid()))

    def close(self) -> None:
        session, self._session = getattr(self, "_session", None), None
        if session is not None:
            session.close()

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def _callback(fn: Any) -> Any:
    """Wrap ``fn`` as a zenoh callback run directly on the zenoh receive thread.

    ``indirect=False`` is marked unstable in zenoh-python; if a future version
    drops the keyword, fall back to the default (a helper Python thread).
    Only used for liveliness changes, which are rare.
    """
    try:
        return zenoh.handlers.Callback(fn, indirect=False)
    except TypeError:  # pragma: no cover - depends on the zenoh version
        return zenoh.handlers.Callback(fn)


class Transport:
    """Messaging endpoint of one participant (``role``) of one run (``run_id``).

    Opens a zenoh peer session on exactly the given endpoints, declares the
    liveliness token ``bdcouple/<run_id>/alive/<role>`` and tracks the tokens
    of all participants of the run.  Messages are dicts (see
    :mod:`common.transport.codec`) published on ``bdcouple/<run_id>/<topic>``.

    Pub/sub has no history: a message published before the receiver's
    subscriber is known to the sender is lost.  Declare every topic a
    participant will receive *before* the others can see it, i.e. pass them
    as ``subscribe=`` to the constructor (subscribed before the token is
    declared, so a peer that has seen the token also knows the subscribers:
    declarations travel in order on the link) and make senders call
    :meth:`wait_for` before their first :meth:`publish`.  Subscribing after
    construction works but is only safe if the protocol guarantees nobody
    sends on that topic yet (measured: subscribing right after the token
    lost the first message in 8 of 15 trials).

    A participant never receives its own publications (publishers are
    declared with ``allowed_destination=REMOTE``); other Transports, even in
    the same process, do.  Two participants that talk must be linked
    directly (one connects to the other, or both listen and gossip links
    them): zenoh peers do not relay.

    Liveliness: the loss of a watched role (see :meth:`watch`) is sticky and
    makes recv/poll/wait_for/check raise ParticipantDied; messages it sent
    before dying are still delivered first.  A clean shutdown also removes
    the token, so a protocol's final "stop" message should be followed by
    :meth:`unwatch` on the receiving side.

    Threads: publish() may be called from any thread; each topic must have a
    single reader (recv/poll).  Callbacks on zenoh threads only update sets
    under ``self._lock``.
    """

    def __init__(
        self,
        run_id: str,
        role: str,
        *,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        timeout: float = 30.0,
        subscribe: Sequence[str] = (),
        key: bytes | None = None,
        links: Links | None = None,
    ) -> None:
        """Open the session; ``timeout`` is the default of recv() and wait_for().

        ``subscribe`` lists topics subscribed before the liveliness token is
        declared (see the class docstring).  ``key`` (the run secret,
        :mod:`common.transport.auth`): every message published is signed
        (a GMAC tag, AES-256-GCM with a key derived from the secret, over the key expression, the
        payload, a sequence number and this session's nonce) and every one received that fails the check
        (forged, altered, replayed, unsigned) is dropped and counted in
        :attr:`dropped`; all the run's participants must have it.  Raises TransportError if the
        names are not valid key chunks, no endpoint is given, or zenoh cannot
        open (e.g. the listen port is in use, or a client's router is not reached in time).
        ``links``: the topology (:mod:`common.transport.links`); default the process's.
        """
        _check_name("run_id", run_id, allow_slash=False)
        _check_name("role", role, allow_slash=False)
        if isinstance(listen, str) or isinstance(connect, str) or isinstance(subscribe, str):
            raise TransportError("listen / connect / subscribe must be sequences of str, not a str")
        if not listen and not connect:
            raise TransportError("a Transport needs at least one listen or connect endpoint")
        if not timeout > 0:
            raise TransportError(f"timeout must be > 0 s, got {timeout!r}")
        self.run_id = run_id
        self.role = role
        self.timeout = float(timeout)
        self.listen = tuple(listen)
        self.connect = tuple(connect)

        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)  # liveliness changed
        self._subs: dict[str, Any] = {}       # topic -> Subscriber[Handler[Sample]]
        self._pubs: dict[str, Any] = {}       # topic -> Publisher
        self._deadlines: dict[str, float] = {}  # topic -> deadline of its blocked recv()
        self._present: set[str] = set()  # tokens alive now
        self._seen: set[str] = set()     # tokens ever seen alive
        self._lost: set[str] = set()     # seen, then gone (sticky)
        self._lost_at: dict[str, float] = {}  # role -> time.monotonic() of its first loss
        self._watched: set[str] = set()
        self._closed = False
        # authentication (key given): every message signed, every received one checked and dropped if it fails
        self._key = key
        self._nonce = secrets.token_bytes(_NONCE_BYTES)
        self._seq = 0
        self._seq_lock = threading.Lock()      # a sequence number and its put, in that order on the wire
        self._last_seq: dict[tuple[bytes, str], int] = {}  # (sender nonce, topic) -> last sequence number accepted
        self._gcm = AESGCM(hashlib.sha256(b"bdcouple run key\0" + key).digest()) if key is not None else None
        self._prefix: dict[str, bytes] = {}    # topic -> its key expression and a separator (bound into each tag)
        self.dropped = 0                       # received messages that failed authentication
        self.signing_s = 0.0                   # s spent signing and checking messages (the run key's cost)
        self._token: Any = None
        self._live_sub: Any = None
        self._wake_all = False           # set by a death: wake every blocked recv()
        self._waker_cv = threading.Condition(threading.Lock())
        self._waker: threading.Thread | None = None

        self.links = links if links is not None else _links.current()
        config = _zenoh_config(self.listen, self.connect, self.links)
        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise TransportError(
                f"cannot open zenoh session for role '{role}' of run '{run_id}' (mode={self.links.mode}, "
                f"listen={list(self.listen)}, connect={list(self.connect)}): {exc}"
            ) from None
        try:
            self._live_sub = self._session.liveliness().declare_subscriber(
                self.key("alive/*"), _callback(self._on_liveliness), history=True
            )
            for topic in subscribe:
                self.subscribe(topic)
            self._token = self._session.liveliness().declare_token(self.key(f"alive/{role}"))
            self._waker = threading.Thread(
                target=self._waker_loop, name=f"bdcouple-waker-{run_id}-{role}", daemon=True
            )
            self._waker.start()
            _OPEN.add(self)
        except BaseException:
            self.close()
            raise
        log.debug(
            "transport %s/%s open: zid=%s listen=%s connect=%s",
            run_id, role, self._session.zid(), list(self.listen), list(self.connect),
        )

    # ------------------------------------------------------------------ keys
    def key(self, topic: str) -> str:
        """Full key expression of ``topic`` in this run: ``bdcouple/<run_id>/<topic>``."""
        return f"{KEY_PREFIX}/{self.run_id}/{topic}"

    def _ensure_open(self) -> None:
        if self._closed:
            raise TransportError(f"transport {self.run_id}/{self.role} is closed")

    # ------------------------------------------------------ background parts
    def _on_liveliness(self, sample: Any) -> None:
        """Liveliness callback (zenoh thread): track PUT/DELETE of the run's tokens."""
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        put = sample.kind == zenoh.SampleKind.PUT
        died = False
        with self._changed:
            if put:
                self._present.add(role)
                self._seen.add(role)
            else:
                self._present.discard(role)
                if role in self._seen:
                    self._lost.add(role)
                    self._lost_at.setdefault(role, time.monotonic())
                    died = role in self._watched
            self._changed.notify_all()
        if not put:
            (log.warning if died else log.debug)(
                "run %s: liveliness token of '%s' lost", self.run_id, role
            )
        if died:
            # _lost is updated above *before* this flag, so a recv() that
            # registered its deadline and then passed check() is woken here.
            with self._waker_cv:
                self._wake_all = True
                self._waker_cv.notify()

    def _wake(self, topic: str) -> None:
        """Put an empty sample to our own subscriber of ``topic`` (wakes Handler.recv())."""
        try:
            self._session.put(self.key(topic), b"", allowed_destination=zenoh.Locality.SESSION_LOCAL)
        except Exception as exc:  # session closing: the reader is woken by undeclare
            log.debug("wake of '%s' failed: %s", topic, exc)

    def _waker_loop(self) -> None:
        """Wake blocked recv() calls whose deadline passed, or all after a death.

        Re-sends every tick while a deadline stays expired, so a lost wake-up
        cannot leave a reader stuck; extra empty samples are skipped by readers.
        """
        while not self._closed:
            with self._waker_cv:
                if not self._wake_all:
                    self._waker_cv.wait(self._next_wait())
                wake_all, self._wake_all = self._wake_all, False
            if self._closed:
                return
            now = time.monotonic()
            for topic, deadline in list(self._deadlines.items()):
                if wake_all or deadline <= now:
                    self._wake(topic)

    def _next_wait(self) -> float:
        """Seconds until the earliest future deadline, capped to one tick.

        Deadlines already past are re-woken once per tick, not in a loop.
        """
        now = time.monotonic()
        ahead = [d - now for d in list(self._deadlines.values()) if d > now]
        return min([_TICK, *ahead])

    # ---------------------------------------------------------------- topics
    def subscribe(self, topic: str) -> None:
        """Queue every message published on ``topic`` from now on (unbounded FIFO, in order).

        Idempotent.  Must happen before the messages are sent; see the class
        docstring for how to avoid losing the first ones.
        """
        self._ensure_open()
        _check_name("topic", topic, allow_slash=True)
        with self._lock:
            if topic in self._subs:
                return
        try:
            sub = self._session.declare_subscriber(
                self.key(topic), zenoh.handlers.FifoChannel(_FIFO_CAPACITY)
            )
        except zenoh.ZError as exc:
            raise TransportError(f"cannot subscribe to '{self.key(topic)}': {exc}") from None
        with self._lock:
            first = self._subs.setdefault(topic, sub)
        if first is not sub:  # lost a race with another thread: keep the first
            sub.undeclare()

    def publish(self, topic: str, msg: dict) -> None:
        """Encode ``msg`` and put it on ``topic`` (reliable, blocking on congestion).

        The Publisher of each topic is declared on first use and cached.
        Raises CodecError for an unencodable message, TransportError if the
        transport is closed or zenoh refuses the put.
        """
        self._ensure_open()
        data = codec.encode(msg)
        pub = self._pubs.get(topic)
        if pub is None:
            pub = self._declare_publisher(topic)
        try:
            if self._key is None:
                pub.put(data)
                return
            with self._seq_lock:  # the sequence numbers in the order of the puts
                pub.put(self._sign(topic, data))
        except zenoh.ZError as exc:
            raise TransportError(f"cannot publish on '{self.key(topic)}': {exc}") from None

    def _declare_publisher(self, topic: str) -> Any:
        _check_name("topic", topic, allow_slash=True)
        try:
            pub = self._session.declare_publisher(
                self.key(topic),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                # Never deliver to this session's own subscribers: a participant
                # does not receive what it publishes (other sessions, even in
                # the same process, do).  Also keeps the empty SESSION_LOCAL
                # wake-up samples the only local traffic on our subscribers.
                allowed_destination=zenoh.Locality.REMOTE,
            )
        except zenoh.ZError as exc:
            raise TransportError(f"cannot declare publisher on '{self.key(topic)}': {exc}") from None
        with self._lock:
            first = self._pubs.setdefault(topic, pub)
        if first is not pub:  # lost a race with another thread: keep the first
            pub.undeclare()
        return first

    def _handler(self, topic: str) -> Any:
        sub = self._subs.get(topic)
        if sub is None:
            raise TransportError(f"topic '{topic}' is not subscribed; call subscribe('{topic}') first")
        return sub.handler

    def recv(self, topic: str, timeout: float | None = None) -> dict:
        """Return the next message of a subscribed ``topic``, waiting up to ``timeout`` s.

        ``timeout`` defaults to ``self.timeout``.  Messages already received
        are returned even if their sender has died since (a final message
        before exit is not lost); when none is queued and a watched
        participant's token is gone, ParticipantDied is raised - at once if
        the loss happens while waiting (the waiter is woken when the DELETE
        arrives).  Raises TransportTimeout(topic, timeout) if nothing
        arrives in time (at most ~0.1 s late), TransportError if the
        transport is closed meanwhile.
        """
        self._ensure_open()
        handler = self._handler(topic)
        # Fast path: a message is already queued.
        sample = handler.try_recv()
        while sample is not None:
            data = sample.payload.to_bytes()
            if data:
                msg = self._decode(data, topic)
                if msg is not None:
                    return msg
            sample = handler.try_recv()  # skip stale wake-ups (and dropped messages)

        wait = self.timeout if timeout is None else float(timeout)
        deadline = time.monotonic() + wait
        self._deadlines[topic] = deadline  # register *before* check(): see _on_liveliness
        try:
            if wait < 2 * _TICK:  # short timeout: let the waker aim at it now
                with self._waker_cv:
                    self._waker_cv.notify()
            while True:
                self._ensure_open()
                self.check()
                if time.monotonic() >= deadline:
                    raise TransportTimeout(topic, wait)
                try:
                    sample = handler.recv()  # blocks without the GIL
                except zenoh.ZError:  # channel closed: subscriber undeclared by close()
                    self._ensure_open()
                    raise TransportError(f"subscriber of '{topic}' closed") from None
                data = sample.payload.to_bytes()
                if data:
                    msg = self._decode(data, topic)
                    if msg is not None:
                        return msg
                # empty sample = wake-up (or a dropped message): loop to re-check death / deadline
        finally:
            self._deadlines.pop(topic, None)

    def _topic_prefix(self, topic: str) -> bytes:
        p = self._prefix.get(topic)
        if p is None:
            p = self._prefix[topic] = self.key(topic).encode() + b"\0"
        return p

    def _sign(self, topic: str, data: bytes) -> bytes:
        """The signed envelope of an encoded message: payload | sequence | nonce | tag (the module's envelope)."""
        t0 = time.perf_counter()
        self._seq += 1
        if self._seq > _MAX_SEQ:  # the tag's nonce would repeat: never within a run (4e9 messages)
            raise TransportError("more than 2^32 messages signed by one process: the run key's nonces are spent")
        trailer = _SEQ.pack(self._seq) + self._nonce
        tag = self._gcm.encrypt(self._nonce + trailer[:4], b"", b"".join((self._topic_prefix(topic), data, trailer)))
        out = b"".join((data, trailer, tag))
        self.signing_s += time.perf_counter() - t0
        return out

    def _decode(self, data: bytes, topic: str) -> dict | None:
        """The message of a received payload; None for one that fails authentication (dropped and
        counted in :attr:`dropped`: a forged, altered, replayed or unsigned message). An undecodable
        one raises CodecError naming the topic (so the sender: ``to_interface/<role>``)."""
        if self._key is not None:
            if len(data) <= _TRAILER:
                return self._drop(topic, "too short to be signed")
            t0 = time.perf_counter()
            body, trailer, tag = data[:-_TRAILER], data[-_TRAILER:-_TAG_BYTES], data[-_TAG_BYTES:]
            try:
                self._gcm.decrypt(trailer[_SEQ.size:] + trailer[:4], tag,
                                  b"".join((self._topic_prefix(topic), body, trailer)))
                ok = True
            except InvalidTag:
                ok = False
            self.signing_s += time.perf_counter() - t0
            if not ok:
                return self._drop(topic, "bad signature")
            seq, sender = _SEQ.unpack_from(trailer)[0], (trailer[_SEQ.size:], topic)
            if seq <= self._last_seq.get(sender, 0):
                return self._drop(topic, f"replayed (sequence {seq})")
            self._last_seq[sender] = seq
            data = body
        try:
            return codec.decode(data)
        except CodecError as exc:
            raise CodecError(f"undecodable message on '{topic}': {exc}") from None

    def _drop(self, topic: str, why: str) -> None:
        self.dropped += 1
        if self.dropped <= _DROP_LOG_LIMIT:
            log.warning("run %s: dropped a message on '%s' that failed authentication (%s)%s", self.run_id, topic,
                        why, "; further ones only counted" if self.dropped == _DROP_LOG_LIMIT else "")
        return None

    def poll(self, topic: str) -> dict | None:
        """Non-blocking recv(): the next queued message, or None.

        Like recv(), raises ParticipantDied when nothing is queued and a
        watched participant has died.
        """
        self._ensure_open()
        handler = self._handler(topic)
        while True:
            sample = handler.try_recv()
            if sample is None:
                self.check()
                return None
            data = sample.payload.to_bytes()
            if data:
                msg = self._decode(data, topic)
                if msg is not None:
                    return msg

    # ----------------------------------------------------------- liveliness
    def watch(self, roles: Sequence[str]) -> None:
        """Treat the loss of any of these roles' tokens as fatal (see check()).

        The run's tokens are tracked from construction on (liveliness
        subscriber with history, so tokens that existed before are seen), so
        a role lost before watch() was called is reported too.
        """
        roles = [roles] if isinstance(roles, str) else list(roles)
        for r in roles:
            _check_name("role", r, allow_slash=False)
        with self._lock:
            self._watched.update(roles)

    def unwatch(self, roles: Sequence[str]) -> None:
        """Stop treating these roles' token loss as fatal (e.g. after a clean stop message)."""
        roles = [roles] if isinstance(roles, str) else list(roles)
        with self._lock:
            self._watched.difference_update(roles)

    def wait_for(self, roles: Sequence[str], timeout: float | None = None) -> None:
        """Block until the tokens of all ``roles`` are present.

        Raises TransportTimeout naming the missing roles (also in its
        ``missing`` attribute) after ``timeout`` (default ``self.timeout``)
        s, and ParticipantDied if a watched role is lost meanwhile.
        """
        roles = [roles] if isinstance(roles, str) else list(roles)
        wait = self.timeout if timeout is None else float(timeout)
        deadline = time.monotonic() + wait
        with self._changed:
            while True:
                self._ensure_open()
                self.check()
                missing = sorted(set(roles) - self._present)
                if not missing:
                    return
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    err = TransportTimeout("alive", wait, waiting_for=", ".join(missing))
                    err.missing = missing
                    raise err
                self._changed.wait(min(remaining, _WAIT_SLICE))

    def alive(self) -> set[str]:
        """Roles of this run whose liveliness token is present now (own role included)."""
        with self._lock:
            return set(self._present)

    def lost(self) -> dict[str, float]:
        """Roles seen alive and then lost, with the ``time.monotonic()`` of the loss (first loss only).

        A role's token goes when its process closes the session, dies, or stops answering for a
        lease (3 s: SIGSTOP, a hung host); the launcher tells these apart by the process's state."""
        with self._lock:
            return dict(self._lost_at)

    def wake(self) -> None:
        """Wake every blocked :meth:`recv` (it re-checks and waits on): lets the main thread run
        its Python signal handlers, which cannot run while it blocks in zenoh."""
        with self._waker_cv:
            self._wake_all = True
            self._waker_cv.notify()

    def check(self) -> None:
        """Raise ParticipantDied(role) if a watched role was seen alive and then lost."""
        dead = self._watched & self._lost  # both only change under the GIL
        if dead:
            raise ParticipantDied(sorted(dead)[0])

    # --------------------------------------------------------------- closing
    def close(self) -> None:
        """Undeclare token, subscribers and publishers, close the session; idempotent.

        A recv() blocked in another thread raises TransportError.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            _OPEN.discard(self)
            entities = [self._token, self._live_sub, *self._subs.values(), *self._pubs.values()]
        with self._waker_cv:
            self._waker_cv.notify()
        if self._waker is not None and self._waker is not threading.current_thread():
            self._waker.join(timeout=2 * _TICK + 1.0)
        for ent in entities:
            if ent is None:
                continue
            try:
                ent.undeclare()  # a subscriber's undeclare also wakes its blocked reader
            except Exception as exc:  # already gone with the session: harmless
                log.debug("undeclare %r failed: %s", ent, exc)
        session = getattr(self, "_session", None)
        if session is not None:
            try:
                session.close()
            except Exception as exc:
                log.debug("session close failed: %s", exc)
        log.debug("transport %s/%s closed", self.run_id, self.role)

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"Transport(run_id={self.run_id!r}, role={self.role!r}, {state})"
