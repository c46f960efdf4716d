"""The package's layout (issue 35): no import cycle among the modules of adele/ (module-level AND
function-local imports count), and no module over 800 lines."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent / "adele"
MAX_LINES = 800
# modules allowed over the limit (none)
LINE_COUNT_SKIP: list = []
# import cycles tolerated (pairs of modules; none): the cycle check ignores an edge between them
KNOWN_CYCLES: list = []


def _modules() -> dict:
    """module name -> path of every adele/**/*.py (a package is its __init__.py)."""
    out = {}
    for p in ROOT.rglob("*.py"):
        rel = p.relative_to(ROOT.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _imports(name: str, path: Path, mods: dict) -> set:
    """The adele modules ``name`` imports anywhere in its file (resolving relative imports, ``from pkg import
    submodule`` and ``import a.b.c`` as an edge to a.b.c)."""
    is_pkg = path.name == "__init__.py"
    pkg = name if is_pkg else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name in mods:
                    out.add(a.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith("adele"):
                continue
            for a in node.names:
                sub = f"{target}.{a.name}"
                if sub in mods:
                    out.add(sub)
                elif target in mods:
                    out.add(target)
    out.discard(name)
    return out


def _graph() -> dict:
    mods = _modules()
    g = {m: _imports(m, p, mods) for m, p in mods.items()}
    for a, b in KNOWN_CYCLES:
        g.get(a, set()).discard(b)
        g.get(b, set()).discard(a)
    return g


def _find_cycle(g: dict):
    """One cycle of ``g`` as a list of modules (first = last), or None."""
    state, stack = {}, []

    def visit(u):
        state[u] = 1
        stack.append(u)
        for v in sorted(g.get(u, ())):
            if state.get(v) == 1:
                return stack[stack.index(v):] + [v]
            if v not in state:
                c = visit(v)
                if c:
                    return c
        stack.pop()
        state[u] = 2
        return None

    for u in sorted(g):
        if u not in state:
            c = visit(u)
            if c:
                return c
    return None


def test_find_cycle_reports_one():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycles():
    cycle = _find_cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_no_module_over_800_lines():
    too_long = []
    for p in sorted(ROOT.rglob("*.py")):
        rel = p.relative_to(ROOT.parent).as_posix()
        if any(rel.startswith(s) for s in LINE_COUNT_SKIP):
            continue
        n = len(p.read_text().splitlines())
        if n > MAX_LINES:
            too_long.append(f"{rel}: {n} lines")
    assert not too_long, "modules over 800 lines: " + ", ".join(too_long)


def test_eval_does_not_depend_on_the_trainer():
    """adele.eval (and what it imports) never reaches adele.train.trainer / adele.train.loop."""
    g = _graph()
    seen, todo = set(), [m for m in g if m.startswith("adele.eval")]
    while todo:
        u = todo.pop()
        if u in seen:
            continue
        seen.add(u)
        todo += g.get(u, ())
    assert not seen & {"adele.train.trainer", "adele.train.loop"}
