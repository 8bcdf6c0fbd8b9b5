"""The protocol's one exception type: every decode/encode failure raises ProtocolError."""


class ProtocolError(ValueError):
    """A frame or message that does not satisfy the contract (bad id, DLC, CRC, range, schema).

    ``kind`` is a short stable label used for per-kind counters (e.g. "wrong_dlc",
    "unknown_id", "wrong_crc", "out_of_range", "bad_schema", "bad_version").
    """

    def __init__(self, message: str, kind: str = "invalid"):
        super().__init__(message)
        self.kind = kind
