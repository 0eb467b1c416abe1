"""The precision task suite: TASKS maps a task name to its Task (benchmarks.sim.task); make_env builds one.

As MuJoCo Playground's registry: `make_env(name)` gives the task in its default config, `make_env(name,
config)` in 'clean' or 'randomized'; `batched_env(name, config, image_hw)` is that env jitted over a batch
of worlds, one per process. Imports benchmarks.sim; benchmarks.sim never imports this package.
"""

import functools

from benchmarks.sim import world as W
from benchmarks.sim.batched import BatchedEnv
from benchmarks.sim.env import Env
from benchmarks.tasks.pick_place import Handover, PlaceRelative, RankBySize, StackOn
from benchmarks.tasks.touch import TouchTop

TASKS = {t.name: t for t in (TouchTop(), PlaceRelative(), StackOn(), RankBySize(), Handover())}
CONFIGS = ("clean", "randomized")  # the suite's: every dataset, base, evaluation and report
# Probe configs (issue 38, step 3), outside the suite until a base is trained on them: Randomized (same
# scenes, table height +-5 cm) with more of what the bank's calibrated geometry (K, T) follows and the pixels
# do not: the overhead camera moved more per episode (camera_jitter: metres per axis, degrees per rotation
# axis) and, in randomized_geometry, its vertical field of view (fovy_jitter: degrees either side of 45).
PROBE_CONFIGS = {
    "randomized_wide_camera": {"camera_jitter": (0.10, 10.0)},
    "randomized_geometry": {"camera_jitter": (0.12, 12.0), "fovy_jitter": 8.0},
}


def make_env(task_name: str, config: str | None = None) -> Env:
    """The env of a registered task in config 'clean', 'randomized' or a PROBE_CONFIGS one (None: the
    task's default_config)."""
    if task_name not in TASKS:
        raise ValueError(f"task: expected one of {sorted(TASKS)}, got {task_name!r}")
    task = TASKS[task_name]
    config = task.default_config if config is None else config
    if config not in CONFIGS and config not in PROBE_CONFIGS:
        raise ValueError(f"config: expected one of {list(CONFIGS) + list(PROBE_CONFIGS)}, got {config!r}")
    randomized = config != "clean"
    return Env(task=task, randomized=randomized, world=W.build(task.world_spec(randomized)),
               **PROBE_CONFIGS.get(config, {}))


@functools.lru_cache(maxsize=32)
def batched_env(task_name: str, config: str, image_hw: tuple[int, int]) -> BatchedEnv:
    """make_env's env jitted over a batch of worlds (benchmarks.sim.batched), one per process and image
    size: collection, evaluation and the diagnostics share its compiles (tens of seconds on the CPU)."""
    return BatchedEnv.of(make_env(task_name, config), tuple(image_hw))
