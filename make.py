#!/usr/bin/env python3
"""Set-up and entry commands; needs only Python >= 3.11.

    python3 make.py run     # create .venv, install, run the paper scenario as separate processes
    python3 make.py test    # create .venv, install with test extras, run the whole test suite

Extra arguments after the verb are passed on (to `formation launch` or to pytest).
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
PY = BIN / "python"


def _ensure_venv(extras: str) -> None:
    if sys.version_info < (3, 11):
        sys.exit(f"make.py: Python >= 3.11 is needed, this is {sys.version.split()[0]}")
    if not PY.exists():
        subprocess.check_call([sys.executable, "-m", "venv", str(VENV)])
    stamp = VENV / f".installed-{extras or 'base'}"
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if stamp.exists() and stamp.read_text() == digest:
        return
    subprocess.check_call([str(PY), "-m", "pip", "install", "-q", "--upgrade", "pip"])
    target = f".[{extras}]" if extras else "."
    subprocess.check_call([str(PY), "-m", "pip", "install", "-q", "-e", target], cwd=ROOT)
    stamp.write_text(digest)


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in {"run", "test"}:
        print(__doc__.strip())
        return 2
    verb, rest = argv[0], argv[1:]
    if verb == "run":
        _ensure_venv("")
        args = rest or ["scenarios/paper-static.toml", "--out", "results/paper-static"]
        return subprocess.call([str(BIN / "formation"), "launch", *args], cwd=ROOT)
    _ensure_venv("test")
    return subprocess.call([str(PY), "-m", "pytest", *rest], cwd=ROOT)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
