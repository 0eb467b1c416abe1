"""Episode seeds: the committed evaluation seeds (seeds.json) and the named seed ranges.

A seed is the reset key jax.random.PRNGKey(seed) of one episode. Demonstrations use seeds from 0 up
(demo_seeds; benchmarks.data.collect refuses to reach FIRST_EVAL_SEED), hyperparameters are chosen on
VALIDATION_SEEDS, and reported numbers use the committed seeds or TEST_SEEDS, on which nothing is tuned.
"demos:START:COUNT" names the demonstrations' own scenes: a fit check (does the policy do what it was
shown?), never a result. JSON only.
"""

from __future__ import annotations

import json
import os

SEEDS_PATH = os.path.join(os.path.dirname(__file__), "seeds.json")
# Above the backbone's scene seeds (benchmarks.run.train_backbone: train from 0, held out from 1_000_000).
VALIDATION_SEEDS = "3000000:50"
TEST_SEEDS = "4000000:100"
FIRST_EVAL_SEED = 3_000_000


def committed_seeds(path: str = SEEDS_PATH) -> dict[str, dict[str, list[int]]]:
    """All committed evaluation seeds: {task: {config: [seed, ...]}} (the one reader of seeds.json)."""
    with open(path) as f:
        return json.load(f)["seeds"]


def load_seeds(task: str, config: str, path: str = SEEDS_PATH) -> list[int]:
    seeds = committed_seeds(path)
    if task not in seeds or config not in seeds[task]:
        raise ValueError(f"seeds: no committed seeds for task {task!r} config {config!r} in {path}")
    return list(seeds[task][config])


def demo_seeds(task: str, config: str, start: int, n: int, field: str = "seed_start + episodes") -> list[int]:
    """The seeds of n demonstrations from start (benchmarks.data.collect's): start, start+1, ... skipping the
    committed evaluation seeds of (task, config), all below FIRST_EVAL_SEED. field: what an error names."""
    held_out = set(committed_seeds().get(task, {}).get(config, []))
    if start + n > FIRST_EVAL_SEED:  # a generous bound: skipped committed seeds only lower the top
        raise ValueError(f"{field}: demonstrations must stay below the evaluation seed ranges "
                         f"({FIRST_EVAL_SEED}), got {start} + {n}")
    seeds, s = [], start
    while len(seeds) < n:
        if s not in held_out:
            seeds.append(s)
        s += 1
    return seeds


def resolve_seeds(task: str, config: str, spec: str = "committed") -> list[int]:
    """Evaluation seeds: "committed" (seeds.json, 20 per task per config), a range "START:COUNT"
    (START >= FIRST_EVAL_SEED), or "demos:START:COUNT", the scenes of demonstrations START.. (a fit check)."""
    if spec == "committed":
        return load_seeds(task, config)
    demos = spec.startswith("demos:")
    start, sep, count = spec.removeprefix("demos:").partition(":")
    if not sep or not start.strip().isdigit() or not count.strip().isdigit() or int(count) < 1:
        raise ValueError(f"seeds: expected 'committed', 'START:COUNT' or 'demos:START:COUNT' with "
                         f"COUNT >= 1, got {spec!r}")
    if demos:
        return demo_seeds(task, config, int(start), int(count), field="seeds")
    if int(start) < FIRST_EVAL_SEED:
        raise ValueError(
            f"seeds: evaluation ranges start at {FIRST_EVAL_SEED} or above (lower seeds are the "
            f"demonstrations' own; name them 'demos:START:COUNT' for a fit check), got {spec!r}"
        )
    return list(range(int(start), int(start) + int(count)))
