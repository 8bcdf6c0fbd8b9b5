"""docs/deploy.md: every command in the guide is one that works.

Each fenced block starts with ``# check: KIND``:

* ``run``: executed with ``bash -euo pipefail`` in a scratch directory that links the
  repository's top-level files (so ``protocol/formation.dbc``, ``docker/...`` resolve and
  generated files stay out of the work tree), the venv's bin first on PATH;
* ``parse``: nothing to run here;
* ``chrony``: the block is a chrony.conf, validated with ``chronyd -p -f``;
* ``hardware`` / ``slow``: needs a robot, a Docker engine or root (the multi-host test).

In every block, each ``formation ...`` command line is parsed by the real CLI parser, and
Python blocks are compiled.  No block goes unchecked: the marker is mandatory.
"""
from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
GUIDE = ROOT / "docs" / "deploy.md"
KINDS = ("run", "parse", "chrony", "hardware", "slow")
# tools a "run" block may need, checked before running it (skip with the reason)
TOOLS = ("hadolint", "docker-compose", "openssl", "gcc", "cantools")


def blocks() -> list[tuple[int, str, str, str]]:
    """(line number, language, kind, body) of every fenced block of the guide."""
    out = []
    lines = GUIDE.read_text().splitlines()
    i = 0
    while i < len(lines):
        m = re.match(r"^```(\w*)\s*$", lines[i])
        if m and m.group(1):
            lang, start, body = m.group(1), i + 1, []
            i += 1
            while not lines[i].startswith("```"):
                body.append(lines[i])
                i += 1
            kind = ""
            if body and (mk := re.match(r"^# check: (\w+)", body[0])):
                kind = mk.group(1)
            out.append((start, lang, kind, "\n".join(body) + "\n"))
        i += 1
    return out


BLOCKS = blocks()
CODE = [b for b in BLOCKS if b[1] != "text" or b[2]]           # the diagram is not a command


def _id(b) -> str:
    return f"line{b[0]}-{b[2] or 'unmarked'}"


def test_every_command_block_is_marked():
    assert len(CODE) >= 10
    bad = [f"line {ln}: {lang} block without '# check: <{'|'.join(KINDS)}>'"
           for ln, lang, kind, _ in CODE if kind not in KINDS]
    assert not bad, bad


def _logical_lines(body: str) -> list[str]:
    return [ln.strip() for ln in body.replace("\\\n", " ").splitlines()]


def _formation_lines(body: str) -> list[list[str]]:
    cmds = []
    for ln in _logical_lines(body):
        if ln.startswith("formation "):
            cmds.append(shlex.split(ln, comments=True))
    return cmds


@pytest.mark.parametrize("block", [b for b in CODE if _formation_lines(b[3])], ids=_id)
def test_formation_command_lines_parse(block):
    from formation import cli
    cli._register_commands()
    parser = cli.build_parser()
    for argv in _formation_lines(block[3]):
        args = parser.parse_args(argv[1:])
        scenario = getattr(args, "scenario", None)
        if scenario:
            assert (ROOT / scenario).is_file(), scenario


@pytest.mark.parametrize("block", [b for b in CODE if b[1] == "python"], ids=_id)
def test_python_blocks_compile(block):
    compile(block[3], f"{GUIDE}:{block[0]}", "exec")


@pytest.mark.parametrize("block", [b for b in CODE if b[2] == "chrony"], ids=_id)
def test_chrony_blocks_are_valid_configs(block, tmp_path):
    chronyd = shutil.which("chronyd")
    if chronyd is None:
        pytest.skip("chronyd not installed (Debian package chrony)")
    conf = tmp_path / "chrony.conf"
    conf.write_text(block[3])
    r = subprocess.run([chronyd, "-p", "-f", str(conf)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr


def _scratch(tmp_path: Path) -> Path:
    d = tmp_path / "work"
    d.mkdir()
    for entry in ROOT.iterdir():
        if entry.name not in (".git", ".venv", "results") and not entry.name.startswith("."):
            (d / entry.name).symlink_to(entry)
    return d


@pytest.mark.parametrize("block", [b for b in CODE if b[2] == "run"], ids=_id)
def test_run_blocks_work(block, tmp_path):
    body = block[3]
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    words = set(re.findall(r"[\w.-]+", body))
    for tool in TOOLS:
        if tool in words and shutil.which(tool, path=env["PATH"]) is None:
            pytest.skip(f"{tool} not installed")
    work = _scratch(tmp_path)
    env["PYTHONPATH"] = str(ROOT)
    r = subprocess.run(["bash", "-euo", "pipefail", "-c", body], cwd=work, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"{GUIDE.name}:{block[0]}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"


def test_documented_outputs():
    """The numbers the guide quotes are the ones the commands print."""
    text = GUIDE.read_text()
    from protocol.can_codec import axis_nodes
    assert str({r: axis_nodes(r) for r in (1, 2, 3)}) in text
    r = subprocess.run([sys.executable, "-m", "protocol.busload"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    first = r.stdout.split("\n\n")[0]
    total = [ln for ln in first.splitlines() if ln.startswith("total")][0].split()
    load500, load1000 = total[-2].rstrip("%"), total[-1].rstrip("%")
    assert f"{load500} % at" in text and f"{load1000} % at" in text, (load500, load1000)
