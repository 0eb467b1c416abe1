"""`make demo`: the whole pipeline on a small suite, end to end, on a 2-core CPU.

    python -m benchmarks.demo [--run demo] [--tasks touch_top] [--episodes 40] [--fast]

1. collect scripted demonstrations (clean + randomized) with `benchmarks.collect` (skipped when the
   data directory already holds them);
2. load the frozen backbone (`--backbone DIR`), or train it with `benchmarks.train_backbone`;
3. train the base (pi05_mini_base); then from the trained base, with the frame params and
   normalisation fitted on the training split before the base was trained: the graft
   (pi05_mini_graft: graft-only warmup, then full fine-tuning, p_drop 0.1, output projections at
   1e-2) and the fair base (pi05_mini_base_fair: the same number of further steps on the same data);
4. evaluate fair base, graft, bank-off and bank-shuffle on Clean and Randomized over the committed
   seeds; 5. print the paper-style table and write benchmarks/results/<run>/ report.md,
   results.json, ablations.png and episode.rrd (rerun, optional).
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time

from benchmarks import report

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclasses.dataclass(frozen=True)
class DemoArgs:
    run: str = "demo"  # results go to benchmarks/results/<run>/, checkpoints to runs/<run>/
    tasks: tuple[str, ...] = ("touch_top",)
    configs: tuple[str, ...] = ("clean", "randomized")
    episodes: int = 40  # scripted demonstrations per task per config
    data_dir: str = "data/demo"
    max_frames: int | None = 1500  # training frames kept (their float16 taps take ~0.7 MB each)
    backbone: str = "benchmarks/assets/minirecon_cpu"  # MiniRecon checkpoint; trained here when missing
    backbone_preset: str = "cpu"  # benchmarks.train_backbone preset used when it must be trained
    base_steps: int = 400
    graft_steps: int = 300
    graft_warmup_steps: int = 60
    batch_size: int = 32
    num_seeds: int = 20  # evaluation seeds per task per config (the committed list has 20)
    num_steps: int = 10  # sampler steps at evaluation
    n_exec: int = 8  # executed prefix of each predicted chunk (horizon 16)
    fast: bool = False  # a smoke run: few demos, steps and seeds (numbers are not meaningful)
    record: bool = True  # write episode.rrd when rerun is installed


def run_demo(a: DemoArgs) -> dict:
    from benchmarks import evaluate as E
    from benchmarks import policy
    from benchmarks import train as T
    from benchmarks.record import rerun_available

    if a.fast:  # smoke run of every stage; a backbone from the tiny `smoke` preset unless one exists
        has_bb = os.path.exists(os.path.join(a.backbone, "config.json"))
        a = dataclasses.replace(
            a, episodes=4, base_steps=20, graft_steps=20, graft_warmup_steps=5, batch_size=8, num_seeds=2,
            num_steps=4, backbone=a.backbone if has_bb else os.path.join("runs", a.run, "backbone_smoke"),
            backbone_preset=a.backbone_preset if has_bb else "smoke", data_dir=f"{a.data_dir}_fast",
        )
    t0 = time.perf_counter()
    times: dict[str, float] = {}
    runs = os.path.join("runs", a.run)
    out_dir = os.path.join(ROOT, "benchmarks", "results", a.run)
    _enable_compile_cache(os.path.join("runs", "jax_cache"))

    _collect(a)
    times["collect_s"] = time.perf_counter() - t0
    _backbone(a)
    times["backbone_s"] = time.perf_counter() - t0 - sum(times.values())

    data = T.DataConfig(root=a.data_dir, tasks=a.tasks, configs=a.configs, max_frames=a.max_frames)
    frames = T.load_frames(data, horizon=policy.host_config("pi05_mini").horizon)
    common = dict(runs_dir=runs, data=data, batch_size=a.batch_size, overwrite=True)
    base = T.get_preset("pi05_mini_base")
    base = dataclasses.replace(
        base,
        exp_name="base",
        steps=a.base_steps,
        **common,
        optimizer=_schedule(base.optimizer, a.base_steps),
    )
    b = T.train(base, frames)
    times["train_base_s"] = time.perf_counter() - t0 - sum(times.values())

    from graft_jax.backbone import load_backbone

    backbone = load_backbone(a.backbone)
    taps = policy.precompute_taps(backbone, frames["rgb"])
    g_cfg = T.get_preset("pi05_mini_graft")
    g_cfg = dataclasses.replace(
        g_cfg,
        exp_name="graft",
        steps=a.graft_steps,
        init_from=b["run_dir"],
        graft_warmup_steps=a.graft_warmup_steps,
        backbone=a.backbone,
        **common,
        optimizer=_schedule(g_cfg.optimizer, a.graft_steps),
    )
    g = T.train(g_cfg, frames, backbone=backbone, taps=taps)
    times["train_graft_s"] = time.perf_counter() - t0 - sum(times.values())
    f_cfg = T.get_preset("pi05_mini_base_fair")
    f_cfg = dataclasses.replace(
        f_cfg,
        exp_name="base_fair",
        steps=a.graft_steps,
        init_from=b["run_dir"],
        **common,
        optimizer=_schedule(f_cfg.optimizer, a.graft_steps),
    )
    f = T.train(f_cfg, frames)
    times["train_fair_base_s"] = time.perf_counter() - t0 - sum(times.values())
    del frames, taps

    raw = {}
    ev = dict(num_seeds=a.num_seeds, num_steps=a.num_steps, n_exec=a.n_exec)
    raw["base"] = E.evaluate(E.load_policy(f["run_dir"]), "base", a.tasks, a.configs, **ev)
    pol = E.load_policy(g["run_dir"], backbone=backbone)
    os.makedirs(out_dir, exist_ok=True)
    rrd = os.path.join(out_dir, "episode.rrd")
    record = a.record and rerun_available()
    if a.record and not record:
        print("rerun is not installed: skipping episode.rrd (pip install rerun-sdk)")
    raw["graft"] = E.evaluate(pol, "graft", a.tasks, a.configs, record_to=rrd if record else None, **ev)
    raw["bank_off"] = E.evaluate(pol, "bank_off", a.tasks, a.configs, **ev)
    raw["bank_shuffle"] = E.evaluate(pol, "bank_shuffle", a.tasks, a.configs, **ev)
    times["evaluate_s"] = time.perf_counter() - t0 - sum(times.values())
    times["total_s"] = time.perf_counter() - t0

    info = {
        "title": f"spatial-graft demo ({', '.join(a.tasks)})",
        "command": " ".join(sys.argv),
        "args": dataclasses.asdict(a),
        "times": {k: round(v, 1) for k, v in times.items()},
        "invariant": g["invariant"],
        "base": "fair base (the base continued for the graft's steps)",
        "episode_rrd": rrd if record else None,
    }
    paths = report.write_report(out_dir, raw, info)
    summary = report.summarize_all(raw)
    print(report.table_markdown(summary))
    print(f"\nwall time {times['total_s'] / 60:.1f} min; report: {paths['report']}")
    return {"paths": paths, "summary": summary, "times": times}


def _schedule(opt, steps: int):
    """The preset's schedule over `steps` updates (warmup at most a tenth of them)."""
    return dataclasses.replace(opt, decay_steps=steps, warmup_steps=min(opt.warmup_steps, steps // 10))


def _collect(a: DemoArgs) -> None:
    """Demonstrations per task and config, collected once (a data dir that has them is reused)."""
    for task in a.tasks:
        for config in a.configs:
            out = os.path.join(a.data_dir, task, config)
            if os.path.exists(os.path.join(out, "meta.json")):
                print(f"demonstrations: reusing {out}")
                continue
            _run(
                [
                    sys.executable,
                    "-m",
                    "benchmarks.collect",
                    "--task",
                    task,
                    "--config",
                    config,
                    "--episodes",
                    str(a.episodes),
                    "--out",
                    out,
                ]
            )


def _backbone(a: DemoArgs) -> None:
    if os.path.isdir(a.backbone) and os.path.exists(os.path.join(a.backbone, "config.json")):
        print(f"backbone: using {a.backbone}")
        return
    _run([sys.executable, "-m", "benchmarks.train_backbone", a.backbone_preset, "--out", a.backbone])


def _run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=os.getcwd(), env=dict(os.environ, PYTHONPATH=ROOT))


def _enable_compile_cache(path: str) -> None:
    """Persistent XLA cache: a second `make demo` skips most compiles."""
    import jax

    jax.config.update("jax_compilation_cache_dir", os.path.abspath(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


def main() -> None:
    import tyro

    run_demo(tyro.cli(DemoArgs))


if __name__ == "__main__":
    main()
