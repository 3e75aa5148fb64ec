"""The package's import graph runs one way: entry points on top, storage below training, no cycles.

Parsed with `ast` (nothing is imported), so the test costs milliseconds and names the offending module and line.
"""

from __future__ import annotations

import ast
import os

import pytest

PKG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "xvla_jax")
ENTRY_POINTS = {"train", "eval", "inspect", "serve", "convert", "plot", "prompts"}
# Lazy imports are for heavy optional packages only; the project's own modules are imported at the top.


def _modules() -> dict[str, str]:
    out = {}
    for root, _, files in os.walk(PKG):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(root, f)
                rel = os.path.relpath(path, os.path.dirname(PKG))[: -len(".py")].replace(os.sep, ".")
                out[rel.removesuffix(".__init__")] = path
    return out


def _imports(path: str) -> list[tuple[str, int, bool]]:
    """(imported xvla_jax module, line, inside a function?) of every project import in the file."""
    tree = ast.parse(open(path).read(), path)
    found = []

    def visit(node, in_function: bool):
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                found.extend((a.name, child.lineno, in_function) for a in child.names if a.name.startswith("xvla_jax"))
            elif isinstance(child, ast.ImportFrom) and child.module and child.module.startswith("xvla_jax"):
                for a in child.names:  # `from xvla_jax import train` imports the module xvla_jax.train
                    found.append((f"{child.module}.{a.name}", child.lineno, in_function))
            visit(child, inner)

    visit(tree, False)
    return found


def _resolve(name: str, modules: dict[str, str]) -> str | None:
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


MODULES = _modules()
GRAPH = {mod: [(_resolve(n, MODULES), line, fn) for n, line, fn in _imports(path)] for mod, path in MODULES.items()}


def _top(mod: str) -> str:
    return mod.split(".")[1] if mod.count(".") else ""


def test_no_module_imports_an_entry_point():
    bad = [
        f"{mod} line {line} imports {dep}"
        for mod, deps in GRAPH.items()
        for dep, line, _ in deps
        if dep and dep.count(".") == 1 and _top(dep) in ENTRY_POINTS and dep != mod
    ]
    assert not bad, bad


def test_storage_does_not_know_training():
    bad = [f"line {line}: {dep}" for dep, line, _ in GRAPH["xvla_jax.checkpoint"] if dep and _top(dep) == "training"]
    assert not bad, f"xvla_jax/checkpoint.py imports training modules: {bad}"


@pytest.mark.parametrize(
    "mod",
    [
        "xvla_jax.train",
        "xvla_jax.eval",
        "xvla_jax.inspect",
        "xvla_jax.serve",
        "xvla_jax.convert",
        "xvla_jax.policy",
        "xvla_jax.checkpoint",
        "xvla_jax.loading",
        "xvla_jax.user_errors",
        "xvla_jax.training.lora",
        "xvla_jax.training.loop",
        "xvla_jax.training.experiment",
        "xvla_jax.training.fake_data",
    ],
)
def test_project_imports_at_the_top(mod):
    late = [f"line {line}: {dep}" for dep, line, in_fn in GRAPH[mod] if in_fn and dep]
    assert not late, f"{mod} imports project modules inside functions (hidden dependencies): {late}"


def test_no_import_cycle():
    graph = {m: {d for d, _, in_fn in deps if d and d != m and not in_fn} for m, deps in GRAPH.items()}
    graph = {m: {d for d in deps if not m.startswith(d + ".")} for m, deps in graph.items()}  # a package's own init
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(d) :] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
