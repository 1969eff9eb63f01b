"""Errors that the CLI maps to exit codes (see CONVENTIONS: 2 bad input, 3 rig fault)."""


class TunnelsidError(Exception):
    """Base of all tunnelsid errors."""

    exit_code = 1


class BadInput(TunnelsidError, ValueError):
    """Bad user input: a one-line message naming the file, field or value. Exit code 2."""

    exit_code = 2


class RigFault(TunnelsidError):
    """A rig fault (link, actuator, balance, flow). The campaign stays resumable. Exit code 3."""

    exit_code = 3


class SafetyAbort(RigFault):
    """A safety limit was reached; the safe sequence has run. Exit code 3."""

    exit_code = 3
