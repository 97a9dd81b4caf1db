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

import os
import stat
from dataclasses import dataclass, field, replace
from pathlib import Path

from common.errors import TransportError

__all__ = ["Links", "MODES", "current", "configure", "from_options", "resolve_options", "certificate_files",
           "read_secret"]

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
    #: TLS (every endpoint ``tls/...``): the CA that signs every certificate of the deployment, and this
    #: process's certificate and key (its server identity when it listens, its client one in mutual TLS)
    tls_ca: str = ""
    tls_cert: str = ""
    tls_key: str = ""
    #: mutual TLS: a listener accepts only peers with a certificate of the CA
    tls_mutual: bool = False
    #: user/password authentication to the router (client mode; the router holds the dictionary)
    user: str = ""
    password: str = field(default="", repr=False)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise TransportError(f"transport mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not self.connect_timeout > 0:
            raise TransportError(f"connect_timeout must be > 0 s, got {self.connect_timeout!r}")
        if any((self.tls_ca, self.tls_cert, self.tls_key)) and not all((self.tls_ca, self.tls_cert, self.tls_key)):
            raise TransportError("TLS needs the CA, a certificate and its key (transport.tls: a `bdcouple certs` folder)")
        if self.tls_mutual and not self.tls_ca:
            raise TransportError("mutual TLS (transport.tls_mutual) needs transport.tls")
        if bool(self.user) != bool(self.password):
            raise TransportError("user/password authentication needs both a user and a password")

    @property
    def tls(self) -> bool:
        return bool(self.tls_ca)


def certificate_files(folder: str | os.PathLike, name: str) -> dict[str, str]:
    """The CA, certificate and key of ``name`` in a folder made by ``bdcouple certs`` (TransportError
    naming the first one missing)."""
    folder = Path(folder)
    files = {"tls_ca": folder / "ca.pem", "tls_cert": folder / f"{name}.pem", "tls_key": folder / f"{name}.key"}
    for path in files.values():
        if not path.is_file():
            raise TransportError(f"no {path.name} in {folder} (make the folder with `bdcouple certs {folder}`)")
    return {k: str(v) for k, v in files.items()}


def read_secret(path: str | os.PathLike) -> str:
    """The first line of a secret file (a password) that must be a regular file readable by its owner
    alone; the content never goes into an error message."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError as exc:
        raise TransportError(f"cannot read the password file {path}: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or stat.S_IMODE(st.st_mode) & 0o077:
            raise TransportError(f"the password file {path} must be a regular file readable by its owner alone "
                                 f"(mode {stat.S_IMODE(st.st_mode):o}: chmod 600 it)")
        data = os.read(fd, 4097)
    finally:
        os.close(fd)
    secret = data.decode("utf-8", "replace").splitlines()[0].strip() if data.strip() else ""
    if not secret:
        raise TransportError(f"the password file {path} is empty")
    return secret


def resolve_options(transport, mode: str | None = None, tls: str | None = None, tls_mutual: bool | None = None,
                    password_file: str | None = None) -> dict:
    """A participant's transport options, each command-line value (None: not given) over the scene's
    ``transport`` section: the keywords of :func:`from_options` besides the role and timeout, and what a
    process hands on to the processes it starts for its role (the LAMMPS engine's MPI ranks)."""
    return {"mode": mode or transport.mode, "tls": str(tls if tls is not None else transport.tls),
            "tls_mutual": bool(tls_mutual if tls_mutual is not None else transport.tls_mutual),
            "password_file": str(password_file if password_file is not None else transport.password_file)}


def from_options(role: str, mode: str, connect_timeout: float, tls: str = "", tls_mutual: bool = False,
                 password_file: str = "") -> Links:
    """A participant's links from its scene's ``transport`` section and command line: ``tls`` a
    ``bdcouple certs`` folder (the role's certificate and, for a client, its ``<role>.password`` if
    there), ``password_file`` the role's password (the user is the role)."""
    files = certificate_files(tls, role) if tls else {}
    if tls and not password_file and mode == "client" and (Path(tls) / f"{role}.password").is_file():
        password_file = str(Path(tls) / f"{role}.password")  # the folder's own: `bdcouple certs` made it
    auth = {"user": role, "password": read_secret(password_file)} if password_file else {}
    if auth and mode != "client":
        raise TransportError("a password (transport.password_file) authenticates a client to its router: "
                             "use it with transport.mode = \"client\"")
    return Links(mode=mode, connect_timeout=connect_timeout, tls_mutual=bool(tls_mutual and tls), **files, **auth)


_CURRENT = Links()


def current() -> Links:
    """The process's links (set by :func:`configure`; the defaults otherwise)."""
    return _CURRENT


def configure(links: Links | None = None, **changes) -> Links:
    """Set the process's links: ``links`` (else the current ones) with ``changes`` applied."""
    global _CURRENT
    _CURRENT = replace(links if links is not None else _CURRENT, **changes)
    return _CURRENT
