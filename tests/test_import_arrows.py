"""The package's import graph runs one way: entry points on top, storage below training, no cycles.

Parsed with `ast` (nothing is imported), so the test costs milliseconds and names the offending module and line.
The picture in docs/architecture.md is drawn from the same graph: `python tests/test_import_arrows.py` rewrites
it, and `test_docs_picture_is_the_current_graph` fails while it is out of date.
"""

from __future__ import annotations

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PKG = os.path.join(ROOT, "xvla_jax")
TESTS = os.path.join(ROOT, "tests")
PICTURE = os.path.join(ROOT, "docs", "architecture.md")
ENTRY_POINTS = {"train", "eval", "inspect", "serve", "convert", "plot", "prompts"}
# Lazy imports are for heavy optional packages only; the project's own modules are imported at the top. These
# function-level project imports are still in the tree (the simulator modules and their tests); no new ones.
KNOWN_LATE = {
    "xvla_jax.sim.demos": {"xvla_jax.data.images", "xvla_jax.data.synthetic"},
    "xvla_jax.sim.eval": {"xvla_jax.data.config", "xvla_jax.data.rlds", "xvla_jax.policy"},
    "xvla_jax.sim.libero": {"xvla_jax.policy", "xvla_jax.serving.batching", "xvla_jax.serving.server"},
    "tests.test_sim_executor": {"xvla_jax.sim.experts"},  # after pytest.importorskip("mujoco")
}


def _modules(top: str = PKG) -> dict[str, str]:
    out = {}
    for root, _, files in os.walk(top):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(root, f)
                rel = os.path.relpath(path, os.path.dirname(top))[: -len(".py")].replace(os.sep, ".")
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


def package_arrows() -> dict[str, set[str]]:
    """Arrows between the top-level modules and subpackages of `xvla_jax`, function-level imports included."""
    out: dict[str, set[str]] = {}
    for mod, deps in GRAPH.items():
        for dep, _, _ in deps:
            a, b = _top(mod), _top(dep) if dep else ""
            if a and b and a != b:
                out.setdefault(a, set()).add(b)
    return out


def mermaid() -> str:
    """The graph as the Mermaid flowchart of docs/architecture.md: entry points in a box on top."""
    rows = ["```mermaid", "flowchart TD", "  subgraph entry[entry points]"]
    rows += [f"    {e}" for e in sorted(ENTRY_POINTS)]
    rows.append("  end")
    arrows = package_arrows()
    rows += [f"  {a} --> {b}" for a in sorted(arrows) for b in sorted(arrows[a])]
    return "\n".join(rows + ["```"])


def _picture_in_docs() -> str:
    text = open(PICTURE).read()
    start = text.index("```mermaid")
    return text[start : text.index("```", start + 3) + 3]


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


def _late_imports(graph: dict) -> list[str]:
    return [
        f"{mod} line {line}: {dep}"
        for mod, deps in graph.items()
        for dep, line, in_fn in deps
        if in_fn and dep and dep not in KNOWN_LATE.get(mod, ())
    ]


def test_package_imports_its_modules_at_the_top():
    late = _late_imports(GRAPH)
    assert not late, f"project modules imported inside functions (hidden dependencies): {late}"


def test_tests_import_project_modules_at_the_top():
    """A test module that needs an optional extra skips at the top (`pytest.importorskip`), then imports."""
    own = {**MODULES, **{m.rpartition(".")[2]: p for m, p in _modules(TESTS).items() if "_fixtures" in m}}
    tests = {m: [(_resolve(n, own), line, fn) for n, line, fn in _imports(p)] for m, p in _modules(TESTS).items()}
    late = _late_imports(tests)
    assert not late, f"test modules import project modules inside functions: {late}"


def test_top_level_parts_import_one_way():
    """No two top-level parts (modules or subpackages) import each other, however indirectly."""
    arrows = package_arrows()

    def reach(a: str, seen: set[str]) -> set[str]:
        for b in arrows.get(a, ()):
            if b not in seen:
                seen.add(b)
                reach(b, seen)
        return seen

    both = sorted(f"{a} <-> {b}" for a in arrows for b in reach(a, set()) if a < b and a in reach(b, set()))
    assert not both, f"top-level parts that import each other: {both}"


def test_docs_picture_is_the_current_graph():
    assert _picture_in_docs() == mermaid(), (
        "docs/architecture.md is out of date: run python tests/test_import_arrows.py"
    )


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


if __name__ == "__main__":  # redraw the picture in docs/architecture.md
    text = open(PICTURE).read().replace(_picture_in_docs(), mermaid())
    with open(PICTURE, "w") as f:
        f.write(text)
    print(f"wrote {PICTURE}")
