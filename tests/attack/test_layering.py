"""The package's floors, read from the source (no module is imported): no import circle among
advrl's modules, none inside advrl.attack even through imports inside functions, and no lower
floor importing a higher one (geometry < envs < eval < attack < tasks; the trainings of the
policy and the world model below eval), not even inside a function."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "advrl"

# floor -> the packages it must never import (its own floor and the ones below it are allowed)
HIGHER = {
    "advrl.geometry": ("advrl.envs", "advrl.eval", "advrl.attack", "advrl.tasks", "advrl.experiments"),
    "advrl.envs": ("advrl.eval", "advrl.attack", "advrl.tasks", "advrl.experiments"),
    "advrl.eval": ("advrl.attack", "advrl.tasks", "advrl.experiments"),
    "advrl.policy": ("advrl.eval", "advrl.attack", "advrl.tasks", "advrl.experiments"),
    "advrl.world_model": ("advrl.eval", "advrl.attack", "advrl.tasks", "advrl.experiments"),
    "advrl.attack": ("advrl.tasks", "advrl.experiments"),
}


def module_files() -> dict[str, Path]:
    """{dotted module name: its file} of every module of advrl."""
    out = {}
    for f in sorted(PACKAGE.rglob("*.py")):
        parts = list(f.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


def imported(path: Path, modules: set[str]) -> list[tuple[str, bool]]:
    """(the advrl module imported, whether inside a function) for every import statement of the
    file (`from a.b import c` names a.b.c when that is a module, else a.b); imports under
    ``if TYPE_CHECKING:`` are left out (they never run)."""
    found = []

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    def visit(node, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and isinstance(child.test, ast.Name) and child.test.id == "TYPE_CHECKING":
                continue
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            names = []
            if isinstance(child, ast.Import):
                names = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom) and child.module and child.level == 0:
                names = [f"{child.module}.{a.name}" for a in child.names]
            for name in names:
                target = resolve(name) if name.startswith("advrl") else None
                if target is not None:
                    found.append((target, inner))
            visit(child, inner)

    visit(ast.parse(path.read_text(encoding="utf-8")), False)
    return found


def import_graph(in_functions: bool) -> dict[str, set[str]]:
    """{module: the advrl modules it imports}: at module level only, or also inside functions."""
    files = module_files()
    names = set(files)
    return {m: {t for t, inner in imported(f, names) if t != m and (in_functions or not inner)}
            for m, f in files.items()}


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles of `graph`: its strongly connected parts of more than one module (Tarjan),
    each sorted."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                part.append(w)
                if w == v:
                    break
            if len(part) > 1:
                out.append(sorted(part))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return sorted(out)


def test_the_circle_finder_finds_circles_and_nothing_else():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}, "f": set()}
    assert circles(graph) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle_among_advrls_modules_at_module_level():
    graph = import_graph(in_functions=False)
    assert len(graph) > 50 and "advrl.attack.closed_loop" in graph["advrl.attack.optimise"]
    assert circles(graph) == []


def test_no_import_circle_inside_the_attack_package_even_through_imports_inside_functions():
    graph = import_graph(in_functions=True)
    attack = {m: {t for t in deps if t.startswith("advrl.attack")} for m, deps in graph.items()
              if m.startswith("advrl.attack")}
    assert circles(attack) == []


@pytest.mark.parametrize("floor", sorted(HIGHER))
def test_a_lower_floor_never_imports_a_higher_one_not_even_inside_a_function(floor):
    files = module_files()
    names = set(files)
    wrong = sorted(f"{m} imports {t}" + (" (inside a function)" if inner else "")
                   for m, f in files.items() if m == floor or m.startswith(floor + ".")
                   for t, inner in imported(f, names) if any(t == h or t.startswith(h + ".") for h in HIGHER[floor]))
    assert wrong == []
