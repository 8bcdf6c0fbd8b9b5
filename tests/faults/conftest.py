import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "stack"))

import pytest  # noqa: E402

from fault_helpers import Stack, scenario  # noqa: E402
from stack_helpers import procs  # noqa: E402,F401  (fixture)


@pytest.fixture
def stack(procs, tmp_path):  # noqa: F811
    """make(extra_toml, duration) -> a running Stack on a paper-static variant; every
    stack made is stopped and closed at the end of the test."""
    made = []

    def make(extra="", duration=40.0):
        s = Stack(procs, tmp_path, scenario(tmp_path, extra, duration))
        made.append(s)
        return s
    yield make
    for s in made:
        s.stop()
        s.close()
