"""The project's exception hierarchy, mapped to exit codes by the CLI.

Every error a user can cause or a run can meet is one of these; library code
never raises a bare ``Exception`` for them and never prints.
"""
from __future__ import annotations


class BdcoupleError(Exception):
    """Base class of every error bdcouple raises on purpose."""

    exit_code = 1


MAX_SHOWN_VALUE = 80  # characters of a bad value's repr in a message (a 200 000-character name is cut)


def shown_value(value: object) -> str:
    """``repr(value)``, cut to MAX_SHOWN_VALUE characters with its full length named."""
    text = repr(value)
    if len(text) <= MAX_SHOWN_VALUE:
        return text
    return f"{text[:MAX_SHOWN_VALUE - 3]}... ({len(text)} characters)"


class SceneError(BdcoupleError):
    """A scene file or an override is invalid: names the field, its value and the allowed range."""

    exit_code = 2

    def __init__(self, field: str, value: object, allowed: str):
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"scene field '{field}' = {shown_value(value)} is invalid: {allowed}")


class SceneErrors(SceneError):
    """Several independent scene errors of one file, reported at once (``bdcouple check``).

    ``errors`` holds the single :class:`SceneError` s in the order found; ``field``, ``value``
    and ``allowed`` are the first one's, so code that handles one SceneError handles this too."""

    def __init__(self, errors: list[SceneError]):
        if not errors:
            raise ValueError("SceneErrors needs at least one SceneError")
        self.errors = list(errors)
        first = self.errors[0]
        self.field, self.value, self.allowed = first.field, first.value, first.allowed
        BdcoupleError.__init__(self, f"{len(self.errors)} scene errors:\n" + "\n".join(f"  {e}" for e in self.errors))

    @property
    def fields(self) -> list[str]:
        return [e.field for e in self.errors]


class RunSizeError(BdcoupleError):
    """A run is estimated too long or too large to start without being asked to (``--yes``)."""

    exit_code = 2


class UsageError(BdcoupleError):
    """A command was given what it cannot use: a run folder that does not exist, too few runs, an
    unknown name (the message lists the known ones)."""

    exit_code = 2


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
