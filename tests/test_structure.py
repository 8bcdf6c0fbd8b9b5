"""Issue 15: the packages import one way (docs/ARCHITECTURE.md, "Import layering").

Every ``import`` of the project's modules (top-level and inside functions, read from the
source, not executed) is mapped to its layer; the layers' graph must have no cycle, and
each layer may import only the layers below it:

    launcher / CLI   formation.cli, formation.launch, the subcommand modules
       |
    agents, plant    the two processes (neither imports the other)
       |
    runtime          formation.runtime: what both processes share (options, buses, Zenoh
       |             sessions, stop flag, atomic writes)
    library          formation: core, scenario, sim, metrics, figures, records, program
       |
    protocol         bytes on the wire and the shared exceptions: imports nothing of ours

``python tests/test_structure.py`` prints the layer graph with one import per edge.
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("formation", "agents", "plant", "protocol")
# formation's modules at the top: the CLI, the launcher, and every module with a subcommand
LAUNCHER = ("formation.cli", "formation.launch", "formation.sweep", "formation.campaign",
            "formation.animate", "formation.rebuild", "formation.worlds")
# what the two processes share, between them and the library
RUNTIME = ("formation.runtime",)
ALLOWED = {                             # layer -> the layers it may import (besides itself)
    "protocol": set(),
    "library": {"protocol"},
    "runtime": {"library", "protocol"},
    "agents": {"runtime", "library", "protocol"},
    "plant": {"runtime", "library", "protocol"},
    "launcher": {"runtime", "library", "protocol", "agents", "plant"},
}
# Imports against the layering still there.  This list may only shrink: an entry no
# longer needed fails the test.
KNOWN: set[tuple[str, str]] = set()


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = f.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def layer(mod: str) -> str:
    top = mod.split(".")[0]
    if top == "formation":
        if mod in RUNTIME:
            return "runtime"
        return "launcher" if any(mod == m or mod.startswith(m + ".") for m in LAUNCHER) else "library"
    return top


def imports(mod: str, path: Path, known: dict) -> set[str]:
    """The project modules ``mod`` imports (an imported name that is a module counts as it)."""
    tree = ast.parse(path.read_text(), str(path))
    pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    found = set()
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(pkg[:len(pkg) - node.level + 1] + ([node.module] if node.module else []))
            subs = [f"{base}.{a.name}" for a in node.names]
            # `from pkg import module` imports that module (pkg's __init__ aside)
            names = subs if all(n in known for n in subs) else [base, *subs]
        elif (isinstance(node, ast.Call) and getattr(node.func, "id", None) == "__import__"
              and node.args and isinstance(node.args[0], ast.Constant)):
            names = [node.args[0].value]
        for n in names:
            while n and n not in known:          # `import a.b.c` imports a.b.c's modules
                n = n.rpartition(".")[0]
            if n and n != mod:
                found.add(n)
    return found


def graph() -> dict[str, set[str]]:
    """module -> the project modules it imports; the CLI also imports every module of its
    COMMAND_MODULES (by name, at start-up)."""
    known = modules()
    g = {m: imports(m, p, known) for m, p in known.items()}
    from formation import cli
    g["formation.cli"] |= set(cli.COMMAND_MODULES)
    return g


def layer_edges(g) -> dict[tuple[str, str], list[tuple[str, str]]]:
    edges: dict[tuple[str, str], list[tuple[str, str]]] = {}
    for a, targets in g.items():
        for b in sorted(targets):
            if layer(a) != layer(b):
                edges.setdefault((layer(a), layer(b)), []).append((a, b))
    return edges


def find_cycle(nodes, edges) -> list[str] | None:
    """A cycle in the directed graph (nodes, edges) as a list of nodes, else None."""
    succ = {n: sorted(b for a, b in edges if a == n) for n in nodes}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in succ[n]:
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state and (c := visit(m)):
                return c
        state[n] = 2
        stack.pop()
        return None
    for n in sorted(nodes):
        if n not in state and (c := visit(n)):
            return c
    return None


def test_find_cycle_finds_one():
    assert find_cycle({"a", "b", "c"}, {("a", "b"), ("b", "c"), ("c", "a")}) == ["a", "b", "c", "a"]
    assert find_cycle({"a", "b", "c"}, {("a", "b"), ("b", "c"), ("a", "c")}) is None


def test_no_import_cycle_between_layers():
    edges = layer_edges(graph())
    cycle = find_cycle(set(ALLOWED), set(edges))
    assert cycle is None, " -> ".join(cycle) + ": " + "; ".join(
        f"{a} imports {b}" for x, y in zip(cycle, cycle[1:]) for a, b in edges[(x, y)][:3])


def test_each_layer_imports_only_the_layers_below():
    bad = [(a, b) for (la, lb), pairs in layer_edges(graph()).items() if lb not in ALLOWED[la]
           for a, b in pairs if (a, b) not in KNOWN]
    assert not bad, "imports against the layering: " + ", ".join(f"{a} -> {b}" for a, b in bad)


def test_known_exceptions_still_needed():
    g = graph()
    stale = [e for e in sorted(KNOWN) if e[1] not in g.get(e[0], ())]
    assert not stale, f"no longer imported, drop from KNOWN: {stale}"


def test_core_imports_nothing_of_the_project_outside_the_core():
    out = {(a, b) for a, bs in graph().items() if a.startswith("formation.core")
           for b in bs if not b.startswith("formation.core")}
    assert not out, sorted(out)


def test_cli_fails_loudly_on_a_command_that_does_not_import(monkeypatch, capsys):
    from formation import cli
    monkeypatch.setattr(cli, "COMMAND_MODULES", cli.COMMAND_MODULES + ("formation.no_such_command",))
    monkeypatch.setattr(cli, "_EXTRA_COMMANDS", [])
    with pytest.raises(SystemExit) as e:
        cli.main(["simulate", "--help"])
    msg = str(e.value)
    assert msg.startswith("formation: error: the formation.no_such_command command does not import")
    assert "\n" not in msg


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    for (la, lb), pairs in sorted(layer_edges(graph()).items()):
        print(f"{la:9s} -> {lb:9s} {len(pairs):3d} imports, e.g. {pairs[0][0]} -> {pairs[0][1]}")
