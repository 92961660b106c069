"""No import cycles: every module of the library imports cleanly in a fresh interpreter, in any order.

Two checks.  Statically, the graph of every import statement in `navrl/` and `envs/` (module level *and* inside
functions, where a cycle can hide behind a lazy import; `TYPE_CHECKING` blocks excepted) has no cycle; an edge to
a package the importer lives in is left out, since Python initialises parent packages first by design.  With no
cycle, no order of imports can find a module half-initialised.  Dynamically, two fresh interpreters import every
module, one in sorted and one in reverse order.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("navrl", "envs")


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The repository modules that `name` imports anywhere in its source."""
    is_package = path.name == "__init__.py"
    found: set[str] = set()

    def resolve(target: str) -> str | None:
        while target and target not in modules:
            target = target.rpartition(".")[0]
        return target or None

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                for sub in child.orelse:
                    visit(sub)
                continue
            if isinstance(child, ast.Import):
                found.update(filter(None, (resolve(a.name) for a in child.names)))
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = name.split(".") if is_package else name.split(".")[:-1]
                    base = base[: len(base) - (child.level - 1)]
                    module = ".".join(base + ([child.module] if child.module else []))
                else:
                    module = child.module or ""
                for alias in child.names:  # `from pkg import submodule` imports the submodule
                    found.update(filter(None, [resolve(f"{module}.{alias.name}")]))
            visit(child)

    visit(ast.parse(path.read_text(), filename=str(path)))
    ancestors = {".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)}
    return found - ancestors - {name}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := dfs(nxt)):
                return found
        state[node] = 2
        stack.pop()
        return None

    for node in sorted(graph):
        if node not in state and (found := dfs(node)):
            return found
    return None


def test_the_import_graph_has_no_cycle():
    modules = _modules()
    graph = {name: _imports(name, path, modules) for name, path in modules.items()}
    assert len(graph) > 40 and graph["navrl.experiment.single_run"]  # the walk found the library
    cycle = _cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def _package(module: str) -> str:
    """The subpackage a module belongs to (``navrl.experiment.run`` -> ``navrl.experiment``)."""
    return ".".join(module.split(".")[:2])


def test_no_cycle_between_packages():
    """Packages import one another one way only: e.g. the run core (`navrl.experiment`) uses the collector backends
    and the learners, the studies use the run core, and `envs.flow` knows nothing of the navigation task."""
    modules = _modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        here = _package(name)
        targets = {_package(t) for t in _imports(name, path, modules)}
        graph.setdefault(here, set()).update(t for t in targets if t != here and not here.startswith(t + "."))
        for t in targets:
            graph.setdefault(t, set())
    assert {"navrl.experiment", "navrl.studies", "navrl.backends", "envs.flow", "envs.navigation"} <= set(graph)
    cycle = _cycle(graph)
    assert cycle is None, "package cycle: " + " -> ".join(cycle)
    assert "envs.navigation" not in graph["envs.flow"], "a flow knows no navigation task"
    assert "navrl.experiment" not in graph["navrl.backends"]


def test_a_training_run_imports_neither_the_planner_nor_the_studies():
    code = ("import sys, navrl.experiment.training, navrl.experiment.single_run, navrl.experiment.stacked_runs\n"
            "print(sorted(m for m in sys.modules if m.startswith(('navrl.planning', 'navrl.studies'))))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip() == "[]", done.stdout


def test_the_run_layer_imports_no_algorithm():
    """`navrl.experiment.run` (a run's directory, logger, schedule, outputs) knows no algorithm: importing it in a
    fresh interpreter imports no `navrl.vracer` module (it once reached eight through `finished_episodes`, which
    lived with V-RACER's factories, and `navrl` itself imported V-RACER eagerly)."""
    code = ("import sys, navrl.experiment.run\n"
            "print(sorted(m for m in sys.modules if m == 'navrl.vracer' or m.startswith('navrl.vracer.')))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip() == "[]", done.stdout
    # the algorithm is still one name away, from navrl itself (PEP 562) and from its old home
    code = ("import navrl, sys\nfrom navrl import VRACERLoss\n"
            "from navrl.experiment.factories import finished_episodes\n"
            "from navrl.experiment.monitor import finished_episodes as f\n"
            "assert f is finished_episodes and 'navrl.vracer.loss' in sys.modules and 'VRACERLoss' in navrl.__all__")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]


def test_the_cycle_check_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_every_module_imports_in_a_fresh_interpreter_in_either_order():
    names = [n for n in _modules() if not n.endswith("__main__")]
    for order in (sorted(names), sorted(names, reverse=True)):
        code = f"import importlib\nfor name in {order!r}:\n    importlib.import_module(name)\n"
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert done.returncode == 0, done.stderr[-3000:]
