"""The processes' shared runtime moved to formation/runtime.py (a layer both agents/ and
plant/ may import); these names stay importable from here for the code and tests that
still use ``agents.runtime``."""
from formation.runtime import (  # noqa: F401
    add_common_args, atomic_save_npz, atomic_write_bytes, atomic_write_json, can_channel,
    can_options, log, make_clock, open_can, open_zenoh, open_zenoh_from_args, percentiles,
    ready_line, set_realtime, StopFlag, team_name,
)
