"""The architecture, checked: each layer imports only from the layers below it, and nothing
imports in a loop (between files or between subpackages). Imports are read from the source
(``ast``), not executed, so a lazy import inside a function counts as much as one at the top."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# Lowest first. A module may import from its own package and from packages of lower layers only.
LAYERS: list[tuple[str, ...]] = [
    ("rig.core",),                                                   # messages, topics, node protocol, config
    ("rig.control", "rig.vision", "rig.signals", "rig.logs",          # maths, vision, signals, MCAP I/O,
     "drivers.can", "drivers.camera"),                                # hardware backends by name
    ("rig.nodes", "rig.analysis"),                                    # pure nodes and the rig graph; log analysis
    ("rig.runners",),                                                 # deterministic scheduler, in-process trial, resim
    ("rig.hosts",),                                                   # Zenoh host, clocks, lockstep, supervisor, recorder
    ("services",),                                                    # one module per service: node + drivers + host
    ("rig.campaigns",),                                               # campaign matrices
    ("rig.cli",),                                                     # the command line
]
PACKAGE_LAYER = {pkg: i for i, layer in enumerate(LAYERS) for pkg in layer}


def package_of(module: str) -> str | None:
    parts = module.split(".")
    for n in (2, 1):
        name = ".".join(parts[:n])
        if name in PACKAGE_LAYER:
            return name
    return None


def modules() -> dict[str, Path]:
    out = {}
    for top in ("rig", "services", "drivers"):
        for path in (ROOT / top).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def imports_of(path: Path, module: str, known: set[str]) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    found = set()
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = module.split(".") if is_pkg else module.split(".")[:-1]
                pkg = pkg[: len(pkg) - node.level + 1]
                base = ".".join(pkg + ([base] if base else []))
            # ``from pkg import sub`` depends on the submodule (and on pkg only if no name is one)
            subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in known]
            names = subs if len(subs) == len(node.names) else [base] + subs
        for n in names:
            # the longest prefix that is one of our modules
            parts = n.split(".")
            for k in range(len(parts), 0, -1):
                cand = ".".join(parts[:k])
                if cand in known:
                    found.add(cand)
                    break
    found.discard(module)
    return found


GRAPH = {m: imports_of(p, m, set(modules())) for m, p in modules().items()}


def test_every_module_belongs_to_a_layer():
    orphans = sorted(m for m in GRAPH if package_of(m) is None and m not in ("rig", "services", "drivers"))
    assert not orphans, f"modules outside every layer: {orphans}"


def test_no_module_imports_from_a_layer_above_or_beside_its_own():
    bad = []
    for mod, deps in GRAPH.items():
        pkg = package_of(mod)
        if pkg is None:
            continue
        for dep in deps:
            dpkg = package_of(dep)
            if dpkg is None or dpkg == pkg:
                continue
            if PACKAGE_LAYER[dpkg] >= PACKAGE_LAYER[pkg]:
                bad.append(f"{mod} -> {dep}")
    assert not bad, "layering broken:\n" + "\n".join(sorted(bad))


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state:
                found = visit(d)
                if found:
                    return found
        state[n] = 2
        stack.pop()
        return None

    for n in sorted(graph):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


@pytest.mark.parametrize("level", ["file", "subpackage"])
def test_there_is_no_import_loop(level):
    if level == "file":
        graph = GRAPH
    else:
        graph: dict[str, set[str]] = {}
        for mod, deps in GRAPH.items():
            p = package_of(mod)
            if p is None:
                continue
            graph.setdefault(p, set()).update(q for d in deps if (q := package_of(d)) and q != p)
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))
