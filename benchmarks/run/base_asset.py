"""Build a shipped base policy: collect, train, export, score.

    python -m benchmarks.run.base_asset gpu_dit      # one GPU, minutes: assets/dit_mini_base (ASSET)
    setsid nohup python -m benchmarks.run.base_asset cpu > base_asset.log 2>&1 &   # 2-core CPU, hours
    python -m benchmarks.run.base_asset cpu --stage export                        # re-export a finished run

Stages (each resumable; `--stage` runs one): `collect` the scripted demonstrations of all 5 tasks,
Clean and Randomized (benchmarks.data.collect, kept when present); `train` the preset's host from scratch
on them (benchmarks.run.train, orbax checkpoints, `--resume` after a kill);
`export` its host weights without optimizer state, stored in bfloat16 so the asset stays under 10 MB
(`--init-from benchmarks/assets/dit_mini_base` and `benchmarks.run.evaluate` read it as any run);
`score` the exported weights per task on the validation seeds (benchmarks.tasks.seeds). The asset's
base.json records the command, commit, machine, wall time, loss curve and per-task success.

The shipped default (ASSET, what the demo and the experiment graft onto) is gpu_dit's export: on one GPU,
`bash benchmarks/gpu/base_asset.sh OUT`. The cpu preset builds the smaller pi05_mini_base, which does
not learn the suite (0/50 per task); gpu_dit's recipe is about 37 core-hours on the CPU.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from typing import Literal

import jax
import jax.numpy as jnp
import tyro

from benchmarks import policy
from benchmarks.analysis import report
from benchmarks.data import collect
from benchmarks.data.fileio import write_json
from benchmarks.run import evaluate as E
from benchmarks.run import train as T
from benchmarks.tasks.seeds import VALIDATION_SEEDS
from graft_jax.train import CheckpointManager, MetricsLog
from graft_jax.train.state import TrainState
from hosts import HostOverrides

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# the shipped default base (demo, experiment): the gpu_dit preset's export, the first base that learns the
# suite (38.4 % Clean on the validation seeds: benchmarks/results/gpu_dit_base)
ASSET = "benchmarks/assets/dit_mini_base"
SUITE_EPISODES = 256  # scripted demonstrations per task per config (trained on at a frame stride of 4)


@dataclasses.dataclass(frozen=True)
class BaseAssetArgs:
    train: T.TrainConfig = T.get_preset("pi05_mini_suite_base")
    episodes: int = SUITE_EPISODES
    out: str = "benchmarks/assets/pi05_mini_base"  # the pi05_mini recipes' (cpu, gpu); gpu_dit: ASSET
    stage: Literal["all", "collect", "train", "export", "score"] = "all"
    seeds: str = VALIDATION_SEEDS  # the per-task score of the asset (never the test seeds)
    num_steps: int = 10  # sampler steps when scoring
    n_exec: int = 12  # executed prefix of each 16-action chunk when scoring
    # worlds per collection rollout; on the 2-core CPU, 16 worlds of rank_by_size randomized hung with
    # every XLA thread asleep (as 50-world evaluation did: benchmarks.run.evaluate.rollout), 8 run
    collect_batch: int = 8


PRESETS = {
    "cpu": (
        "2-core CPU, in the background: 4k steps x batch 32 (about 65 min alone).",
        BaseAssetArgs(train=dataclasses.replace(T.get_preset("pi05_mini_suite_base"), exp_name="suite_base")),
    ),
    "gpu": (
        "one GPU: 256 demonstrations per task per config, 20k steps x batch 128 (the same host; minutes).",
        BaseAssetArgs(
            train=dataclasses.replace(
                T.get_preset("pi05_mini_suite_base"),
                exp_name="suite_base_gpu",
                steps=20_000,
                batch_size=128,
                microbatches=1,  # slices pay off in a CPU's cache; a GPU wants the whole batch at once
                save_interval=1000,
                log_interval=100,
                optimizer=dataclasses.replace(T.get_preset("pi05_mini_suite_base").optimizer,
                                              warmup_steps=500, decay_steps=20_000),
            ),
            collect_batch=64,
        ),
    ),
    "gpu_dit": (
        "one GPU, the recipe of the CPU validation runs (benchmarks/results/touch_scale): the DiT host "
        "with a conv stem, 512 demonstrations per task per config at every 2nd frame (1024 overflow the lent "
        "machine's 64 GiB disk: 65 GB of shards), 12k steps x batch "
        "256; no image augmentation (it blinds this host to its images: benchmarks/results/dit3_base).",
        BaseAssetArgs(
            train=dataclasses.replace(
                T.get_preset("pi05_mini_suite_base"),
                host="dit_mini_base",
                host_overrides=HostOverrides(stem_strides=(2, 2, 3)),
                exp_name="suite_base_gpu_dit",
                data=dataclasses.replace(T.SUITE_DATA, frame_stride=2),
                steps=12_000,
                batch_size=256,
                microbatches=1,
                save_interval=1000,
                log_interval=100,
                optimizer=dataclasses.replace(T.get_preset("pi05_mini_suite_base").optimizer,
                                              warmup_steps=300, decay_steps=12_000),
            ),
            episodes=512,
            out="benchmarks/assets/dit_mini_base",
            collect_batch=64,
        ),
    ),
    "smoke": (
        "seconds-scale plumbing check (tests): tiny data and steps; the numbers mean nothing.",
        BaseAssetArgs(
            train=dataclasses.replace(
                T.get_preset("pi05_mini_suite_base"),
                exp_name="suite_base_smoke",
                host="pi05_tiny_base",
                data=T.DataConfig(root="data/suite_smoke", tasks=("touch_top",)),
                steps=4,
                batch_size=4,
                save_interval=2,
                log_interval=1,
                optimizer=T.OptimizerConfig(peak_lr=1e-3, warmup_steps=1, decay_steps=4),
                progress=False,
            ),
            episodes=2,
            out="runs/base_asset_smoke",
            seeds="3000000:2",
            num_steps=2,
            n_exec=4,
            collect_batch=2,
        ),
    ),
}


def build(a: BaseAssetArgs) -> dict:
    cfg = a.train
    t0 = time.perf_counter()
    if a.stage in ("all", "collect"):
        collect_suite(cfg.data.root, cfg.data.tasks, cfg.data.configs, a.episodes, a.collect_batch,
                      image_hw=tuple(cfg.host_config().image_hw))
    if a.stage in ("all", "train"):
        resume = os.path.isdir(os.path.join(cfg.run_dir, "checkpoints"))
        out = T.train(dataclasses.replace(cfg, resume=resume))
        if not out["finished"]:
            print(f"train: stopped at step {out['step']} of {cfg.steps}; run the same command to continue")
            return {"finished": False, "step": out["step"]}
    record = None
    if a.stage in ("all", "export"):
        # the whole build's wall only when this process ran it all (a staged build: train_wall_s)
        record = export(cfg.run_dir, a.out, build_s=time.perf_counter() - t0 if a.stage == "all" else None)
    if a.stage in ("all", "score"):
        record = score(a.out, a.seeds, a.num_steps, a.n_exec)
    return record or {}


def collect_suite(root: str, tasks, configs, episodes: int, batch: int, image_hw=(72, 96),
                  workers: int | None = None) -> None:
    """Demonstrations per task and config, each collected once (a data dir holding them is reused).

    In this process, `workers` datasets at a time in threads (default: one per CPU, at most 2): a dataset's
    wall is mostly its single-threaded XLA compiles, which a second thread overlaps, and they land in the
    process's shared benchmarks.tasks.batched_env, so an evaluation at the same batch size (the experiment's
    and the demo's: 10 worlds on the CPU) compiles nothing again. A finished run of more episodes continues
    the dir (collect). A failed dataset stops the others that have not started and is named.
    """
    pending = []
    for task in tasks:
        for config in configs:
            out = os.path.join(root, task, config)
            if _collected(out) >= episodes:
                print(f"demonstrations: reusing {out}")
                continue
            shards = -(-episodes // batch)  # equal shards: one compiled batch shape
            pending.append(collect.CollectArgs(task=task, config=config, episodes=episodes, out=out,
                                               batch=-(-episodes // shards), height=image_hw[0],
                                               width=image_hw[1]))
    if not pending:
        return

    def one(args: collect.CollectArgs) -> None:
        print("+", args.command(), flush=True)
        try:
            collect.collect(args)
        except Exception as e:
            raise RuntimeError(f"collect into {args.out} failed: {type(e).__name__}: {e}") from e
        print(f"demonstrations: {args.out} ({_collected(args.out)} episodes)", flush=True)

    with concurrent.futures.ThreadPoolExecutor(workers or min(2, os.cpu_count() or 1)) as pool:
        futures = [pool.submit(one, args) for args in pending]
        for f in concurrent.futures.as_completed(futures):
            if f.exception() is not None:
                for other in futures:
                    other.cancel()
                raise f.exception()


def _collected(out: str) -> int:
    """Episodes attempted in a data dir; meta.json is rewritten per shard, so a killed run counts fewer."""
    try:
        with open(os.path.join(out, "meta.json")) as f:
            return int(json.load(f)["n_attempted"])
    except (OSError, KeyError, ValueError):
        return 0


def export(run_dir: str, out: str, build_s: float | None = None, command: str | None = None) -> dict:
    """The run's final host weights (bfloat16, no optimizer state) as a checkpoint at `out`, + base.json.
    command: what built the run, for the record (None: this process's base_asset command line)."""
    src = CheckpointManager(os.path.join(run_dir, "checkpoints"))
    step = src.latest_step()
    meta = src.read_meta(step)

    pol = policy.load_policy(run_dir)
    params = dict(pol.params)  # the host's weights in bf16; frame params and the rest stay exact
    params["host"] = jax.tree.map(
        lambda x: x.astype(jnp.bfloat16) if jnp.issubdtype(x.dtype, jnp.floating) else x, params["host"]
    )
    state = TrainState(step=jnp.asarray(step, jnp.int32), params=params, opt_state={},
                       rng=jax.random.PRNGKey(0))
    if os.path.exists(out):
        shutil.rmtree(out)
    CheckpointManager(os.path.join(out, "checkpoints"), max_to_keep=1).save(
        state, {**meta, "exported_from": os.path.relpath(run_dir, ROOT), "stored_dtype": "bfloat16"}
    )
    curve, train_wall = _resumed_curve(MetricsLog(os.path.join(run_dir, "metrics.jsonl")).read())
    cfg = meta["config"]
    record = {
        "what": f"{cfg['host']} "
                + (f"continued from {cfg['init_from']}" if cfg.get("init_from") else "trained from scratch")
                + f" on {', '.join(cfg['data']['tasks'])}, "
                f"{' and '.join(cfg['data']['configs'])} "
                "(host weights only, stored in bfloat16; evaluated as stored)",
        "command": command or _build_command(sys.argv[1:]),
        "train_config": meta["config"],
        "step": int(step),
        "commit": _git_commit(),
        "machine": _machine(),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "train_wall_s": round(train_wall, 1),
        "build_wall_s": None if build_s is None else round(build_s, 1),
        "loss_curve": curve,
        "size_bytes": _dir_bytes(out),
    }
    _write_record(out, record)
    print(f"exported step {step} of {run_dir} -> {out} ({record['size_bytes'] / 1e6:.1f} MB)")
    return record


def _build_command(argv: list[str]) -> str:
    """The command that builds the asset: argv without `--stage X` (stages of one build share it)."""
    keep, skip = [], False
    for arg in argv:
        if skip or arg.startswith("--stage"):
            skip = arg == "--stage"  # "--stage X" is two words, "--stage=X" one
            continue
        keep.append(arg)
    return " ".join(["python -m benchmarks.run.base_asset", *keep])


def _resumed_curve(log: list[dict]) -> tuple[list[list], float]:
    """(step, loss) pairs and the training wall time of a run that may have been killed and resumed.

    Each process logs wall_s from its own start, and a resumed one restarts from its last checkpoint,
    so steps a killed process logged past that checkpoint are dropped and the segments' walls summed.
    """
    curve, walls = [], [0.0]
    for r in log:
        if "loss" not in r:
            continue
        if curve and r["step"] <= curve[-1][0]:  # a resumed process: its steps replace the killed one's
            curve = [c for c in curve if c[0] < r["step"]]
        if r.get("wall_s", walls[-1]) < walls[-1]:  # a new process's clock
            walls.append(0.0)
        curve.append([r["step"], round(r["loss"], 5)])
        walls[-1] = r.get("wall_s", walls[-1])
    return curve, sum(walls)


def score(out: str, seeds: str, num_steps: int, n_exec: int) -> dict:
    """Per-task success of the exported base on `seeds`, written into base.json."""
    pol = policy.load_policy(out)
    meta_cfg = pol.meta["config"]
    tasks, configs = tuple(meta_cfg["data"]["tasks"]), tuple(meta_cfg["data"]["configs"])
    raw = E.evaluate(pol, "base", tasks, configs, seeds=seeds, num_steps=num_steps, n_exec=n_exec)
    summary = {c: report.summarize(r["per_task"]) for c, r in raw.items()}
    record = _read_record(out)
    record["score"] = {
        "seeds": seeds, "num_steps": num_steps, "n_exec": n_exec,
        "per_config": {c: {"avg": round(s["avg"], 1), "avg_se": round(s["avg_se"], 1),
                           "per_task": {t: {k: round(v, 1) if isinstance(v, float) else v
                                            for k, v in r.items()} for t, r in s["per_task"].items()}}
                       for c, s in summary.items()},
        "machine": _machine(),
    }
    _write_record(out, record)
    for c, s in summary.items():
        rates = ", ".join(f"{t} {r['rate']:.0f}%" for t, r in s["per_task"].items())
        print(f"base {c}: avg {s['avg']:.1f}% +- {s['avg_se']:.1f} ({rates})")
    return record


def _read_record(out: str) -> dict:
    with open(os.path.join(out, "base.json")) as f:
        return json.load(f)


def _write_record(out: str, record: dict) -> None:
    write_json(os.path.join(out, "base.json"), record)


def _dir_bytes(path: str) -> int:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)


def _git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def _machine() -> str:
    dev = jax.devices()[0]
    return f"{platform.node() or 'host'}: {os.cpu_count()} CPUs, {dev.platform} {dev.device_kind}"


def main() -> None:
    build(tyro.extras.overridable_config_cli(PRESETS))


if __name__ == "__main__":
    main()
