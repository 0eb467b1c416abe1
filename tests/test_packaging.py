"""Dependency direction (docs/architecture.md): graft_jax and hosts import without mujoco or rerun installed,
no module of graft_jax, hosts or benchmarks takes part in an import cycle, and benchmarks import a host
only through the public API: the registry (hosts) or a family package (hosts.pi05, hosts.dit), never a
submodule (hosts.pi05.flow) or the shared internals (hosts.core)."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The core install (pyproject's dependencies) is jax, flax, optax, orbax, jaxtyping and numpy. Poison every
# package the extras bring, import every graft_jax and hosts module, then run the invariant on a random
# graft: any import of an extra fails, and Proposition 1's zero drift must come out bitwise.
# (msgpack is not among them: flax itself imports it.)
EXTRAS = ("mujoco", "rerun", "cv2", "tyro", "tqdm", "augmax", "gymnasium", "websockets", "matplotlib",
          "pyarrow", "safetensors", "benchmarks")
_SCRIPT = f"""
import importlib, pkgutil, sys
for name in {EXTRAS!r}:
    sys.modules[name] = None
import graft_jax, hosts
mods = []
for pkg in (graft_jax, hosts):
    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        if not m.name.endswith("__main__"):  # the CLIs parse with tyro, an extra
            importlib.import_module(m.name)
            mods.append(m.name)
assert not any(k.split(".")[0] in {EXTRAS!r} and sys.modules[k] is not None for k in sys.modules), \
    sorted(k for k in sys.modules if k.split(".")[0] in {EXTRAS!r})
from graft_jax.config import preset
from graft_jax.invariant import check_invariant, random_graft
report = check_invariant(random_graft(preset("mini"), 3), preset("mini"), 0)
assert report.criterion == "strict" and len(report.blocks) == preset("mini").num_blocks
assert all(b.bitwise_zero and b.max_abs_zero == 0.0 and b.min_norm_nonzero > 0 for b in report.blocks)
print(len(mods))
"""


def test_graft_jax_and_hosts_import_and_run_the_invariant_on_the_core_install():
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    cmd = [sys.executable, "-c", _SCRIPT]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert int(out.stdout.strip().splitlines()[-1]) >= 15  # every module of both packages was imported


def test_the_core_dependencies_are_the_six_the_extras_are_the_rest():
    """pyproject: the core install lists jax, flax, optax, orbax-checkpoint, jaxtyping and numpy only; every
    package poisoned above comes from an extra, and dev (what make installs) pulls in every extra."""
    import tomllib

    project = tomllib.loads((Path(ROOT) / "pyproject.toml").read_text())["project"]
    name = lambda req: re.split(r"[<>=\[ ;]", req, maxsplit=1)[0]  # noqa: E731
    assert sorted(map(name, project["dependencies"])) == sorted(
        ["jax", "flax", "optax", "orbax-checkpoint", "jaxtyping", "numpy"])
    extras = project["optional-dependencies"]
    assert "spatial-graft[bench,viz,serve]" in extras["dev"]
    provided = {name(r) for k in ("bench", "viz", "serve", "dev") for r in extras[k]}
    imports = {"cv2": "opencv-python-headless", "rerun": "rerun-sdk"}
    assert {imports.get(m, m) for m in EXTRAS if m != "benchmarks"} <= provided


PACKAGES = ("graft_jax", "hosts", "benchmarks")


def _module_name(path: Path, root: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root: Path = Path(ROOT), packages=PACKAGES, external: bool = False) -> dict[str, set[str]]:
    """module -> the project modules its execution imports (in functions too), parents of targets included.

    Importing a.b.c runs a/__init__ and a/b/__init__ first, so those count as targets too, except the
    importer's own packages (already running by the time the importer runs). external: the modules outside
    `packages` it names too (mujoco, mujoco.mjx, ...; tests/test_layering.py follows only project modules).
    """
    files = {_module_name(p, root): p for pkg in packages for p in (root / pkg).rglob("*.py")}
    graph = {}
    for mod, path in files.items():
        own = {".".join(mod.split(".")[:i]) for i in range(1, mod.count(".") + 2)}
        is_pkg = path.name == "__init__.py"
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative import
                    anchor = mod.split(".")[: len(mod.split(".")) - node.level + is_pkg]
                    base = ".".join(anchor + ([base] if base else []))
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for name in names:
                parts = name.split(".")
                targets |= {".".join(parts[:i]) for i in range(1, len(parts) + 1)}
        outside = {t for t in targets if t.split(".")[0] not in packages} if external else set()
        graph[mod] = {t for t in targets if t in files and t not in own} | outside
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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


def test_cycle_finder_finds_a_package_init_cycle(tmp_path):
    """The shape of the old sim <-> tasks cycle: a.x imports a.y.z, whose package a.y imports a.x."""
    (tmp_path / "a" / "y").mkdir(parents=True)
    (tmp_path / "a" / "__init__.py").write_text("")
    (tmp_path / "a" / "x.py").write_text("def f():\n    from a.y import z\n")
    (tmp_path / "a" / "y" / "__init__.py").write_text("from a import x\n")
    (tmp_path / "a" / "y" / "z.py").write_text("from . import w\n")
    (tmp_path / "a" / "y" / "w.py").write_text("import numpy\n")
    graph = import_graph(tmp_path, ("a",))
    assert graph["a.y.z"] == {"a.y.w"}  # the relative import resolved; its own package a.y is not an edge
    assert cycles(graph) == [["a.x", "a.y"]]


def test_no_import_cycles():
    graph = import_graph()
    assert len(graph) >= 50  # every module of the three packages was parsed
    assert cycles(graph) == []


def private_imports(graph: dict[str, set[str]], importer: str = "benchmarks", package: str = "hosts"):
    """'module -> target' for each module of `importer` that imports a private module of `package`: a
    submodule of a family (package.X.Y) or package.core."""
    return sorted(f"{m} -> {t}" for m, targets in graph.items() if m.split(".")[0] == importer
                  for t in targets if t.startswith(package + ".")
                  and (t.count(".") >= 2 or t == package + ".core"))


def test_private_import_finder_flags_every_form(tmp_path):
    (tmp_path / "hosts" / "pi05").mkdir(parents=True)
    (tmp_path / "hosts" / "core").mkdir(parents=True)
    (tmp_path / "benchmarks").mkdir()
    for f in ("hosts/__init__.py", "hosts/pi05/__init__.py", "hosts/pi05/flow.py", "hosts/core/__init__.py",
              "hosts/core/flow.py", "benchmarks/__init__.py"):
        (tmp_path / f).write_text("")
    (tmp_path / "benchmarks" / "a.py").write_text("from hosts.pi05.flow import loss_fn\n")
    (tmp_path / "benchmarks" / "b.py").write_text("from hosts.pi05 import flow\n")
    (tmp_path / "benchmarks" / "c.py").write_text("def f():\n    import hosts.pi05.flow\n")
    (tmp_path / "benchmarks" / "d.py").write_text(
        "from hosts.pi05 import loss_fn\nimport hosts.pi05\nimport hosts\n")
    (tmp_path / "benchmarks" / "e.py").write_text("from hosts.core import flow\n")
    graph = import_graph(tmp_path, ("hosts", "benchmarks"))
    assert private_imports(graph) == [*(f"benchmarks.{m} -> hosts.pi05.flow" for m in "abc"),
                                      "benchmarks.e -> hosts.core", "benchmarks.e -> hosts.core.flow"]


def test_benchmarks_use_only_the_public_api_of_hosts():
    assert private_imports(import_graph()) == []


# Pieces joined at run time so this file does not match itself.
_MACHINE_PATH = re.compile(
    "|".join(
        [
            "/" + "work/",  # this development machine's checkouts
            "/" + "home/[A-Za-z0-9_.-]+/",
            "/" + "root/",
            "/" + "Users/[A-Za-z0-9_.-]+/",
            r"[A-Z]:\\" + r"\\Users",
            r"\.\./" + "shared",  # the folder beside the development checkout, absent in a clone
        ]
    )
)
_SOURCE_SUFFIXES = (".py", ".md", ".toml", ".sh", ".cfg", ".ini", ".yaml", ".yml")
_SOURCE_DIRS = ("graft_jax", "hosts", "benchmarks", "tests", "notebooks", "docs", ".ci")


def machine_paths(root: Path) -> list[str]:
    """'file:line: text' of every source, test or doc line that names a path of one machine."""
    files = [root / n for n in ("Makefile", "pyproject.toml", "README.md") if (root / n).exists()]
    for d in _SOURCE_DIRS:
        files += [p for p in (root / d).rglob("*")
                  if p.is_file() and (p.suffix in _SOURCE_SUFFIXES or p.name == "run")]  # .ci/run, not run/
    hits = []
    for path in sorted(files):
        for i, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if _MACHINE_PATH.search(line):
                hits.append(f"{path.relative_to(root)}:{i}: {line.strip()}")
    return hits


def test_machine_path_finder_flags_absolute_and_sibling_paths(tmp_path):
    (tmp_path / "tests").mkdir()
    bad = ["/" + "work/main/x.npz", "/" + "home/alice/ckpt", "../" + "shared/reference/a.npz"]
    text = "\n".join(f"P = {p!r}" for p in bad) + "\nQ = 'tests/data/a.npz'\n"  # repo-relative: fine
    (tmp_path / "tests" / "t.py").write_text(text)
    assert [h.split(":")[1] for h in machine_paths(tmp_path)] == ["1", "2", "3"]


def test_no_source_or_test_file_names_a_machine_path():
    """The repository stands on its own: a clone anywhere, with nothing beside it, runs its tests."""
    assert machine_paths(Path(ROOT)) == []
