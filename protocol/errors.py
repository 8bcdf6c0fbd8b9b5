"""The exceptions every layer may raise, in the bottom package so that none imports
upwards for them: ProtocolError (every decode/encode failure) and UsageError (an option
or set-up mistake, one line on stderr and exit status 2; formation.program)."""


class ProtocolError(ValueError):
    """A frame or message that does not satisfy the contract (bad id, DLC, CRC, range, schema).

    ``kind`` is a short stable label used for per-kind counters (e.g. "wrong_dlc",
    "unknown_id", "wrong_crc", "out_of_range", "bad_schema", "bad_version").
    """

    def __init__(self, message: str, kind: str = "invalid"):
        super().__init__(message)
        self.kind = kind


class UsageError(Exception):
    """A command-line or set-up mistake: printed as one line, exit status 2."""
