"""Episode seeds: the committed evaluation seeds (seeds.json) and the named seed ranges.

A seed is the reset key jax.random.PRNGKey(seed) of one episode. Demonstrations use seeds from 0 up
(benchmarks.collect refuses to reach FIRST_EVAL_SEED), hyperparameters are chosen on VALIDATION_SEEDS,
and reported numbers use the committed seeds or TEST_SEEDS, on which nothing is tuned. JSON only.
"""

from __future__ import annotations

import json
import os

SEEDS_PATH = os.path.join(os.path.dirname(__file__), "seeds.json")
# Above the backbone's scene seeds (benchmarks.train_backbone: train from 0, held out from 1_000_000).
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


def resolve_seeds(task: str, config: str, spec: str = "committed") -> list[int]:
    """Evaluation seeds: "committed" (seeds.json, 20 per task per config) or a range "START:COUNT"."""
    if spec == "committed":
        return load_seeds(task, config)
    start, sep, count = spec.partition(":")
    if not sep or not start.strip().isdigit() or not count.strip().isdigit() or int(count) < 1:
        raise ValueError(f"seeds: expected 'committed' or 'START:COUNT' with COUNT >= 1, got {spec!r}")
    if int(start) < FIRST_EVAL_SEED:
        raise ValueError(
            f"seeds: evaluation ranges start at {FIRST_EVAL_SEED} or above (lower seeds are the "
            f"demonstrations' own), got {spec!r}"
        )
    return list(range(int(start), int(start) + int(count)))
