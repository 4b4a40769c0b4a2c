"""Structure rules of the package (DESIGN.md, "One owner per concept" and "Layout"), checked on
the source text: no module reads another object's private members, and imports form no circle
(lazy imports inside functions count: a circle is a circle even when it only closes at run time).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "torchtrack"

#: underscore names that are public API of the standard library (NamedTuple, os._exit)
ALLOWED = {"_replace", "_asdict", "_fields", "_field_defaults", "_make", "_exit"}
#: receivers that are the object's own (self, cls, a super() call)
OWN = {"self", "cls"}


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES.get(name, Path()).name == "__init__.py"


def private_accesses(source: str) -> list[tuple[int, str]]:
    """(line, text) of every ``<expr>._name`` whose receiver is not the object itself (self, cls,
    super()) or a class defined in the same module, and of every ``from module import _name``."""
    tree = ast.parse(source)
    own = OWN | {n.name for n in tree.body if isinstance(n, ast.ClassDef)}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module != "__future__":
            found += [(node.lineno, f"from {'.' * node.level}{node.module or ''} import {a.name}")
                      for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
        if not isinstance(node, ast.Attribute):
            continue
        attr = node.attr
        if not attr.startswith("_") or attr.startswith("__") or attr in ALLOWED:
            continue
        recv = node.value
        if isinstance(recv, ast.Name) and recv.id in own:
            continue
        if isinstance(recv, ast.Call) and isinstance(recv.func, ast.Name) and recv.func.id == "super":
            continue
        found.append((node.lineno, f"{ast.unparse(recv)}.{attr}"))
    return found


def import_edges(module: str, source: str) -> set[str]:
    """Package modules that ``module`` imports (at the top or inside functions)."""
    package = module if _is_package(module) else module.rpartition(".")[0]
    edges = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            edges |= {a.name for a in node.names if a.name in MODULES}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for a in node.names:
                sub = f"{target}.{a.name}"
                if sub in MODULES:
                    edges.add(sub)
                elif target in MODULES:
                    edges.add(target)
    edges.discard(module)
    return edges


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _graph() -> dict[str, set[str]]:
    return {m: import_edges(m, p.read_text()) for m, p in MODULES.items()}


def test_no_private_access_across_modules():
    bad = [f"{p.relative_to(PACKAGE.parent)}:{line}: {text}"
           for p in MODULES.values() for line, text in private_accesses(p.read_text())]
    assert not bad, "private members read from outside their object:\n" + "\n".join(bad)


def test_no_import_cycles():
    cycles = import_cycles(_graph())
    assert not cycles, "import circles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_rules_catch_what_they_should():
    src = ("import a\n\nclass C:\n    def f(self, m):\n"
           "        return self._x, m._y, super()._z, t._replace(a=1), C._w\n")
    assert [t for _, t in private_accesses(src)] == ["m._y"]
    assert [t for _, t in private_accesses("from .motions import _model, Motion\n")] == ["from .motions import _model"]
    assert import_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert import_edges("torchtrack.track.tracker", "from . import fusion as fu\nfrom ..body import Actor\n") == {
        "torchtrack.track.fusion", "torchtrack.body"}
