"""Dependency direction (DESIGN.md): graft_jax and hosts import without mujoco or rerun installed."""

from __future__ import annotations

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Poison the two packages, then import every graft_jax and hosts module: any import of them fails.
_SCRIPT = """
import importlib, pkgutil, sys
for name in ("mujoco", "rerun"):
    sys.modules[name] = None
import graft_jax, hosts
mods = []
for pkg in (graft_jax, hosts):
    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        if not m.name.endswith("__main__"):
            importlib.import_module(m.name)
            mods.append(m.name)
assert not any(k.startswith(("benchmarks", "mujoco", "rerun")) and sys.modules[k] is not None
               for k in sys.modules), sorted(k for k in sys.modules if k.startswith("benchmarks"))
print(len(mods))
"""


def test_graft_jax_and_hosts_import_without_mujoco_rerun_or_benchmarks():
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    cmd = [sys.executable, "-c", _SCRIPT]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert int(out.stdout.strip().splitlines()[-1]) >= 15  # every module of both packages was imported
