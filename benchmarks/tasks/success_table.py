"""Scripted-expert and random-policy success over the committed seeds (benchmarks/tasks/seeds.json).

    PYTHONPATH=. python -m benchmarks.tasks.success_table            # all 5 tasks x 2 configs x 20 seeds
    PYTHONPATH=. python -m benchmarks.tasks.success_table --tasks touch_top --num-seeds 4

Prints the table and writes benchmarks/results/expert_success.json (command, device, date, numbers).
The expert predicts chunks of CHUNK actions and executes the first EXECUTE (the paper's 32 / 24); the random
policy draws every action uniformly from the gym action space. State only (no rendering).
Imports benchmarks.sim and benchmarks.tasks only.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from benchmarks.data.fileio import write_json
from benchmarks.sim import env as E
from benchmarks.sim import sim_jit
from benchmarks.tasks import TASKS, make_env
from benchmarks.tasks.gym_env import action_space
from benchmarks.tasks.seeds import load_seeds

CHUNK, EXECUTE = 32, 24
BATCH = 40  # worlds per compiled call: the expert and the random policy on 20 seeds at once
OUT_PATH = os.path.join(os.path.dirname(__file__), "..", "results", "expert_success.json")


def evaluate(
    task: str, config: str, seeds: list[int], env: E.Env | None = None, batch: int = BATCH
) -> tuple[np.ndarray, np.ndarray]:
    """Per-seed episode success (bool [n]) of the expert and of the random policy, in vmapped batches.

    env: an env built elsewhere (a task variant such as RankBySize(metric=True)) instead of make_env's.
    batch: worlds per compiled call (smaller ones dodge the 2-core CPU's XLA stall: benchmarks.run.evaluate).
    """
    if batch < 1:
        raise ValueError(f"batch: expected >= 1, got {batch}")
    env = make_env(task, config) if env is None else env
    lo, hi = _action_bounds()
    n_chunks = -(-env.episode_steps // EXECUTE)

    def run(seed_key, expert):
        def act(state, key):
            rnd = jax.random.uniform(key, (CHUNK, 8), minval=lo, maxval=hi)
            return jnp.where(expert, env.expert(state, CHUNK), rnd)

        s = env.reset(seed_key)
        s, _ = E.rollout(env, s, act, CHUNK, EXECUTE, n_chunks, key=jax.random.fold_in(seed_key, 1))
        return s.success

    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds] * 2)
    expert = jnp.arange(2 * len(seeds)) < len(seeds)
    # fixed-size batches (padded): one compile, bounded memory
    fn, n = sim_jit(jax.vmap(run)), keys.shape[0]
    pad = -n % batch
    keys = jnp.concatenate([keys, jnp.repeat(keys[:1], pad, 0)])
    expert = jnp.concatenate([expert, jnp.zeros(pad, bool)])
    ok = np.concatenate(
        [np.asarray(fn(keys[i : i + batch], expert[i : i + batch])) for i in range(0, n, batch)]
    )
    return ok[: len(seeds)], ok[len(seeds) : n]


def _action_bounds():
    space = action_space()
    return jnp.asarray(space.low), jnp.asarray(space.high)


def markdown(rows: list[dict]) -> str:
    """The README table: expert / random success in percent (n seeds), clean and randomized."""
    by = {(r["task"], r["config"]): r for r in rows}
    head = "| task | expert clean | expert randomized | random clean | random randomized |"
    lines = [head, "|---|---|---|---|---|"]
    for task in dict.fromkeys(r["task"] for r in rows):
        cells = []
        for pol in ("expert", "random"):
            for config in ("clean", "randomized"):
                r = by.get((task, config))
                cells.append("-" if r is None else f"{100 * r[pol]:.0f}% (n={r['n']})")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class TableArgs:
    tasks: tuple[str, ...] = tuple(TASKS)
    configs: tuple[str, ...] = ("clean", "randomized")
    num_seeds: int = 20
    out: str = OUT_PATH
    merge: bool = False
    """update the rows of an existing --out file"""


def main(argv=None) -> dict:
    a = tyro.cli(TableArgs, args=argv, description=__doc__.splitlines()[0])
    rows: list[dict] = []
    for task in a.tasks:
        for config in a.configs:
            seeds = load_seeds(task, config)[: a.num_seeds]
            t0 = time.time()
            exp, rnd = evaluate(task, config, seeds)
            rows.append(
                {
                    "task": task,
                    "config": config,
                    "n": len(seeds),
                    "expert": float(exp.mean()),
                    "random": float(rnd.mean()),
                    "expert_failed_seeds": [s for s, ok in zip(seeds, exp, strict=True) if not ok],
                    "seconds": round(time.time() - t0, 1),
                }
            )
            r = rows[-1]
            _write(a, argv, rows)  # after every row: a long run that is cut off keeps what it measured
            print(
                f"{task:15s} {config:10s} n={r['n']:2d} expert {100 * r['expert']:5.1f}%  "
                f"random {100 * r['random']:5.1f}%  ({r['seconds']} s)",
                flush=True,
            )
    result = _write(a, argv, rows)
    print(markdown(result["rows"]))
    print(f"wrote {a.out}")
    return result


def _write(a, argv, rows: list[dict]) -> dict:
    """Write rows (merged with an existing --out file's other rows if --merge) with command, device, date."""
    command = "python -m benchmarks.tasks.success_table " + " ".join(argv or sys.argv[1:])
    commands = [command]
    if a.merge and os.path.exists(a.out):  # keep rows of (task, config) pairs not rerun this time
        with open(a.out) as f:
            old = json.load(f)
        done = {(r["task"], r["config"]) for r in rows}
        rows = [r for r in old["rows"] if (r["task"], r["config"]) not in done] + rows
        commands = [c for c in old.get("commands", [old.get("command")]) if c != command] + commands
    result = {
        "commands": commands,
        "device": str(jax.devices()[0]),
        "date": datetime.datetime.now(datetime.UTC).isoformat(),
        "chunk": CHUNK,
        "execute": EXECUTE,
        "rows": rows,
    }
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    write_json(a.out, result)
    return result


if __name__ == "__main__":
    main()
