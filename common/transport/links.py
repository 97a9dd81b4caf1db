"""How a process's Zenoh session reaches the others: the topology (and, later, its security).

Two topologies (docs/protocol.md, "Topologies"):

* ``peer`` (the default, and what ``bdcouple run`` uses on loopback): the leading process listens,
  the others connect to it. Zenoh peers do not relay for each other, so every pair that exchanges
  messages needs a direct link: each solver connects to the interface.
* ``client``: every process connects to a Zenoh router (``bdcouple router``) and the router routes
  every message and liveliness token between them. Only the router listens, the processes need only
  reach it (containers, NAT, one open port, one server certificate). Measured cost: one extra hop
  per message (``bdcouple bench transport``).

A Zenoh *peer* that only connects to a router is not reached by the other peers (it has no
endpoint to be dialed, and the router does not relay between peers): that is why the router
topology uses clients.

The CLI (:mod:`common.cli.main`) sets the process's :class:`Links` from the scene's ``transport``
section and its options before a participant starts; :class:`common.transport.session.Transport`
uses them unless given others. This module imports no zenoh.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

from common.errors import TransportError

__all__ = ["Links", "MODES", "current", "configure"]

#: the topologies a participant's session may take
MODES = ("peer", "client")


@dataclass(frozen=True)
class Links:
    """A participant's way onto the run's Zenoh network.

    ``mode``: ``peer`` (direct links, see the module docstring) or ``client`` (through a router).
    ``connect_timeout`` (s): a client's longest wait for its router when the session opens (the
    scene's ``transport.handshake_timeout``); a peer keeps dialling in the background instead."""

    mode: str = "peer"
    connect_timeout: float = 120.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise TransportError(f"transport mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not self.connect_timeout > 0:
            raise TransportError(f"connect_timeout must be > 0 s, got {self.connect_timeout!r}")


_CURRENT = Links()


def current() -> Links:
    """The process's links (set by :func:`configure`; the defaults otherwise)."""
    return _CURRENT


def configure(links: Links | None = None, **changes) -> Links:
    """Set the process's links: ``links`` (else the current ones) with ``changes`` applied."""
    global _CURRENT
    _CURRENT = replace(links if links is not None else _CURRENT, **changes)
    return _CURRENT
