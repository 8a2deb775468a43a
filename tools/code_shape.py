"""The shape of the package: its import graph by role and its longest functions.

    python tools/code_shape.py [PACKAGE_DIR]      # default: hrc_torchrl

Prints, for the package's import graph (every ``import``/``from ... import`` of the package,
module level and inside functions, plus ``importlib.import_module("...")`` strings):

- the *units*: each sub-package (``sim/``, ``learn/``, ...) and each module at the package root;
- the floors: units grouped by the longest chain of imports below them (floor 0 imports no
  other unit); units that import each other (a cycle) share one floor and are listed together;
- the arrows that run back up: unit-to-unit imports inside such cycles (a lower floor reaching
  a higher one), each with the file and line that makes it;
- the ten longest functions (lines from ``def`` to the last line of the body).
"""

from __future__ import annotations

import ast
import sys
from collections import defaultdict
from pathlib import Path


def unit_of(module: str, pkg: str) -> str:
    parts = module.split(".")
    if parts[0] != pkg:
        return ""
    return parts[1] if len(parts) > 1 else "__init__"


def imports_of(path: Path, pkg: str) -> list[tuple[str, int]]:
    tree = ast.parse(path.read_text())
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == pkg:  # from pkg import sub
                out += [(f"{pkg}.{a.name}", node.lineno) for a in node.names]
            elif node.module.startswith(pkg + "."):
                out.append((node.module, node.lineno))
        elif isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names if a.name.startswith(pkg + ".")]
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant)
              and str(node.args[0].value).startswith(pkg + ".")):
            out.append((node.args[0].value, node.lineno))
    return out


def sccs(nodes, edges):
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            out.append(comp)

    sys.setrecursionlimit(10000)
    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return out


def main(argv: list[str]) -> int:
    root = Path(argv[0] if argv else "hrc_torchrl")
    pkg = root.name
    files = sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts)
    edges: dict[str, set[str]] = defaultdict(set)
    where: dict[tuple[str, str], list[str]] = defaultdict(list)
    units = set()
    funcs = []
    for f in files:
        rel = f.relative_to(root.parent)
        src = unit_of(".".join(rel.with_suffix("").parts), pkg)
        units.add(src)
        for mod, line in imports_of(f, pkg):
            dst = unit_of(mod, pkg)
            if dst and dst != src:
                edges[src].add(dst)
                where[(src, dst)].append(f"{rel}:{line}")
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                funcs.append((node.end_lineno - node.lineno + 1, f"{rel}:{node.lineno}", node.name))
    comps = sccs(units, edges)
    comp_of = {u: i for i, c in enumerate(comps) for u in c}
    floor: dict[int, int] = {}
    for i, c in enumerate(comps):  # Tarjan emits components in reverse topological order
        below = [floor[comp_of[w]] for u in c for w in edges[u] if comp_of[w] != i]
        floor[i] = 1 + max(below) if below else 0
    by_floor = defaultdict(list)
    for i, c in enumerate(comps):
        by_floor[floor[i]].append("+".join(sorted(c)) if len(c) > 1 else next(iter(c)))
    print(f"{pkg}: {len(files)} files, {len(units)} units, {len(by_floor)} floors")
    for fl in sorted(by_floor):
        print(f"  floor {fl}: {', '.join(sorted(by_floor[fl]))}")
    back = [(u, w) for u in units for w in edges[u] if comp_of[u] == comp_of[w]]
    n_back = sum(len(where[e]) for e in back)
    print(f"arrows inside import cycles (run back up): {len(back)} unit pairs, {n_back} import "
          "statements")
    for u, w in sorted(back):
        print(f"  {u} -> {w}: {', '.join(where[(u, w)])}")
    print("ten longest functions (lines):")
    for n, loc, name in sorted(funcs, reverse=True)[:10]:
        print(f"  {n:4d}  {name}  {loc}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
