"""`make demo`: the main job at CPU size: graft onto the shipped base and measure what it changes.

    python -m benchmarks.run.demo [--tasks touch_top place_relative stack_on] [--seeds 4000000:30] [--fast]

The experiment (benchmarks.run.experiment) on a small slice, sized for <= 15 min on a quiet 2-core CPU:
1. collect a few scripted demonstrations per task and config (kept when the data dir has them; the
   same seeds the shipped base was trained on, so both arms continue on the base's own data);
2. from the shipped base (benchmarks/assets/dit_mini_base, trained on all 5 tasks on one GPU by
   `python -m benchmarks.run.base_asset gpu_dit`): train the graft (graft-only warmup, then full fine-tuning,
   p_drop 0.1) and the fair base (the base continued) for the same steps on the same data;
3. evaluate base, graft and bank-off on Clean and Randomized over the first seeds of the test range, and
   the diagnostics of the trained graft (benchmarks.analysis.diagnostics) on 10 validation seeds;
4. write benchmarks/results/<run>/ report.md (table, per task, the claims, a plain verdict with pooled SEs,
   the diagnostics, the stage table with wall and CPU seconds), results.json, ablations.png,
   diagnostics.png and episode.rrd (rerun, optional);
5. evaluate the shipped GPU-trained graft and fair base (`--shipped`, the arms of `make experiment
   gpu_taught`: benchmarks/assets/experiment_gpu_taught_{graft,base_fair}) on the same tasks and seeds
   (benchmarks.run.experiment --eval-only, into benchmarks/results/<run>/shipped_<shipped>/), and print
   both tables, each labelled with where its weights were trained.
"""

from __future__ import annotations

import dataclasses
import json
import sys

import tyro

from benchmarks.analysis import report
from benchmarks.run import train as T
from benchmarks.run.base_asset import ASSET
from benchmarks.run.experiment import ROOT, ExperimentArgs, StageClock, budget_line, run_experiment
from graft_jax.modes import Mode
from hosts import GraftOverrides

DEMO_TASKS = ("touch_top", "place_relative", "stack_on")
BUDGET_MIN = 15  # of wall on a quiet 2-core CPU from a fresh clone; the report's stage table checks it


@dataclasses.dataclass(frozen=True)
class DemoArgs:
    run: str = "demo"  # results go to benchmarks/results/<run>/, checkpoints to runs/<run>/
    base: str = ASSET
    tasks: tuple[str, ...] = DEMO_TASKS
    configs: tuple[str, ...] = ("clean", "randomized")
    episodes: int = 10  # scripted demonstrations per task per config (10: one batch of evaluate.MAX_WORLDS)
    frame_stride: int = 2  # every 2nd frame of them: the frozen taps are precomputed for half the frames
    data_dir: str = "data/demo"
    backbone: str = "benchmarks/assets/minirecon_cpu"
    steps: int = 120  # of each arm
    graft: GraftOverrides = GraftOverrides(warmup_steps=20)  # the graft arm's switches (hosts.GraftOverrides)
    batch_size: int = 16
    seeds: str = "4000000:30"  # the first 30 seeds of the test range (benchmarks.tasks.seeds)
    num_steps: int = 10  # sampler (Euler) steps at evaluation
    n_exec: int = 12  # executed prefix of each predicted chunk (horizon 16)
    # validation seeds of benchmarks.analysis.diagnostics (None: skip): 10, one evaluation batch, reuses
    # its compiles
    diagnostics_seeds: str | None = "3000000:10"
    fast: bool = False  # a smoke run: few demos, steps and seeds (numbers are not meaningful)
    record: bool = True  # write episode.rrd when rerun is installed
    # this run's evaluated modes; bank-shuffle is left to the shipped arms' run (the budget's room for 5.)
    modes: tuple[Mode, ...] = ("base", "graft", "bank_off")
    # the experiment run whose shipped arms (benchmarks/assets/<shipped>_{graft,base_fair}) are evaluated
    # beside this run's own (None, or --fast: not)
    shipped: str | None = "experiment_gpu_taught"


def to_experiment(a: DemoArgs) -> ExperimentArgs:
    if a.fast:
        a = dataclasses.replace(a, episodes=2, steps=4, graft=dataclasses.replace(a.graft, warmup_steps=1),
                                batch_size=4, seeds=f"{a.seeds.split(':')[0]}:2", num_steps=2,
                                data_dir=f"{a.data_dir}_fast", tasks=a.tasks[:1], diagnostics_seeds=None)
    return ExperimentArgs(
        run=a.run, base=a.base, data=T.DataConfig(root=a.data_dir, tasks=a.tasks, configs=a.configs,
                                          frame_stride=a.frame_stride),
        episodes=a.episodes, backbone=a.backbone, steps=a.steps, graft=a.graft,
        batch_size=a.batch_size, seeds=a.seeds, num_steps=a.num_steps, n_exec=a.n_exec,
        collect_batch=a.episodes, record=a.record, diagnostics_seeds=a.diagnostics_seeds, modes=a.modes,
        budget_min=None if a.fast else BUDGET_MIN,
    )


def shipped_experiment(a: DemoArgs) -> ExperimentArgs | None:
    """Step 5: a.shipped's shipped arms, evaluated (--eval-only) on the demo's tasks, configs and seeds."""
    if a.shipped is None or a.fast:
        return None
    own = to_experiment(a)
    return dataclasses.replace(own, run=a.shipped, eval_only=True, modes=("base", "graft"), record=False,
                               diagnostics_seeds=None, eval_tasks=a.tasks,
                               results_dir=f"{ROOT}/benchmarks/results/{a.run}/shipped_{a.shipped}")


def main() -> None:
    a = tyro.cli(DemoArgs)
    command = "python -m benchmarks.run.demo " + " ".join(sys.argv[1:])
    clocks = StageClock(), StageClock()  # each report's stage table is its own part's
    own = run_experiment(to_experiment(a), clock=clocks[0], command=command)
    shipped_args = shipped_experiment(a)
    if shipped_args is None:
        return
    shipped = run_experiment(shipped_args, clock=clocks[1], command=command)
    print(f"\n## Trained here: this machine, {a.steps} steps x {a.batch_size} from {a.base}\n")
    print(report.table_markdown(own["summary"]))
    print(f"\n## Trained on {shipped_machine(a.shipped)}: the shipped {a.shipped} arms, evaluated here\n")
    print(report.table_markdown(shipped["summary"]))
    print("\n" + budget_line(clocks[0].rows + clocks[1].rows, BUDGET_MIN) + "(both parts' stages)")


def shipped_machine(run: str) -> str:
    """The machine and budget the shipped graft of run was trained on, from its asset's base.json."""
    with open(f"{ROOT}/benchmarks/assets/{run}_graft/base.json") as f:
        rec = json.load(f)
    cfg = rec["train_config"]
    return f"{rec['machine']}, {cfg['steps']} steps x {cfg['batch_size']} ({rec['date'][:10]})"


if __name__ == "__main__":
    main()
