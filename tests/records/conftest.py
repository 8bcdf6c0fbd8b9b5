import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "stack"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "faults"))

from stack_helpers import procs  # noqa: E402,F401  (fixture)
