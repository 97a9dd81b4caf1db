"""The project's exception hierarchy, mapped to exit codes by the CLI.

Every error a user can cause or a run can meet is one of these; library code
never raises a bare ``Exception`` for them and never prints.
"""
from __future__ import annotations


class BdcoupleError(Exception):
    """Base class of every error bdcouple raises on purpose."""

    exit_code = 1


class SceneError(BdcoupleError):
    """A scene file or an override is invalid: names the field, its value and the allowed range."""

    exit_code = 2

    def __init__(self, field: str, value: object, allowed: str):
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"scene field '{field}' = {value!r} is invalid: {allowed}")


class UnitError(BdcoupleError):
    """A quantity string could not be parsed or has the wrong dimension."""

    exit_code = 2


class TransportError(BdcoupleError):
    """Messaging failed (session could not open, bad message, size limit)."""

    exit_code = 3


class CodecError(TransportError):
    """A message could not be encoded or decoded (unsupported type, size limit, corrupt bytes)."""


class TransportTimeout(TransportError):
    """No message arrived on a key expression within the timeout."""

    def __init__(self, topic: str, timeout: float, waiting_for: str = ""):
        self.topic = topic
        self.timeout = timeout
        who = f" from {waiting_for}" if waiting_for else ""
        super().__init__(f"no message on '{topic}'{who} within {timeout:g} s")


class ParticipantDied(TransportError):
    """A participant's liveliness token vanished, or it sent an error stop."""

    exit_code = 4

    def __init__(self, role: str, reason: str = "liveliness token lost"):
        self.role = role
        self.reason = reason
        super().__init__(f"participant '{role}' died: {reason}")


class ProtocolError(TransportError):
    """A peer sent a message that violates the protocol (version, ordering, shapes)."""


class SolverError(BdcoupleError):
    """A solver cannot proceed: unstable time step, blow-up (NaN, energy growth), singular system."""

    exit_code = 5
