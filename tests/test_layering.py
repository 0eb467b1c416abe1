"""The layering that docs/architecture.md states, checked statically (ast, no import runs): graft_jax imports
neither hosts nor benchmarks; hosts imports no benchmarks; benchmarks.sim imports nothing of
benchmarks.tasks; benchmarks.run.serve imports no simulator (benchmarks.sim, benchmarks.tasks, mujoco). Each
is checked through the transitive closure over the project's own modules (imports inside functions count),
and a breach is named by its import chain."""

from __future__ import annotations

from collections import deque
from pathlib import Path

from test_packaging import import_graph

# (the modules of this scope, what none of them may import, directly or through project modules)
RULES = (
    ("graft_jax", ("hosts", "benchmarks", "mujoco", "rerun")),
    ("hosts", ("benchmarks", "mujoco", "rerun")),
    ("benchmarks.sim", ("benchmarks.tasks",)),
    ("benchmarks.run.serve", ("benchmarks.sim", "benchmarks.tasks", "mujoco")),
)


def _within(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def import_chain(graph: dict[str, set[str]], start: str, forbidden) -> list[str] | None:
    """The shortest chain start -> ... -> a forbidden module, following project modules only; None if
    there is none."""
    prev: dict[str, str | None] = {start: None}
    queue = deque([start])
    while queue:
        mod = queue.popleft()
        for target in sorted(graph.get(mod, ())):
            if target in prev:
                continue
            prev[target] = mod
            if _within(target, forbidden):
                chain = [target]
                while prev[chain[-1]] is not None:
                    chain.append(prev[chain[-1]])
                return chain[::-1]
            if target in graph:  # a project module: what it imports runs too
                queue.append(target)
    return None


def breaches(graph: dict[str, set[str]], rules=RULES) -> list[str]:
    """'a -> b -> c' for every module of a rule's scope with a chain to what the rule forbids."""
    out = []
    for scope, forbidden in rules:
        for mod in sorted(m for m in graph if _within(m, (scope,))):
            chain = import_chain(graph, mod, forbidden)
            if chain:
                out.append(" -> ".join(chain))
    return out


def _tree(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_breach_finder_names_the_chain_of_each_old_breach(tmp_path):
    """The shapes issue 39 removed: serve -> evaluate -> the simulator, and sim's gym adapter importing the
    task registry (inside a function too); a clean import of a sibling is no breach."""
    _tree(tmp_path, {
        "graft_jax/__init__.py": "", "graft_jax/a.py": "import numpy\n",
        "hosts/__init__.py": "from graft_jax import a\n",
        "benchmarks/__init__.py": "",
        "benchmarks/run/__init__.py": "",
        "benchmarks/run/serve.py": "from benchmarks import wire\nfrom benchmarks.run import evaluate\n",
        "benchmarks/wire.py": "import msgpack\n",
        "benchmarks/run/evaluate.py": "from benchmarks.tasks import batched_env\n",
        "benchmarks/sim/__init__.py": "",
        "benchmarks/sim/env.py": "import mujoco\nfrom mujoco import mjx\n",
        "benchmarks/sim/gym_env.py": "def make():\n    from benchmarks.tasks import TASKS\n",
        "benchmarks/tasks/__init__.py": "from benchmarks.sim import env\n",
    })
    graph = import_graph(tmp_path, ("graft_jax", "hosts", "benchmarks"), external=True)
    assert breaches(graph) == ["benchmarks.sim.gym_env -> benchmarks.tasks",
                               "benchmarks.run.serve -> benchmarks.run.evaluate -> benchmarks.tasks"]
    assert import_chain(graph, "benchmarks.run.serve", ("mujoco",)) == [
        "benchmarks.run.serve", "benchmarks.run.evaluate", "benchmarks.tasks", "benchmarks.sim.env", "mujoco"]
    _tree(tmp_path, {"graft_jax/a.py": "def f():\n    import hosts\n", "hosts/__init__.py": "import rerun\n"})
    graph = import_graph(tmp_path, ("graft_jax", "hosts", "benchmarks"), external=True)
    assert breaches(graph)[:2] == ["graft_jax.a -> hosts", "hosts -> rerun"]


def test_the_project_keeps_the_documented_layering():
    graph = import_graph(external=True)
    parsed = {"benchmarks.run.serve", "benchmarks.sim.env", "benchmarks.tasks.gym_env", "graft_jax.modes"}
    assert parsed <= set(graph)  # every package was parsed
    assert breaches(graph) == []
