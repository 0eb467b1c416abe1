"""`make demo`: the whole pipeline on a small suite, end to end, on a 2-core CPU.

    python -m benchmarks.demo [--run demo] [--tasks touch_top] [--episodes 24] [--fast]

1. collect scripted demonstrations (clean + randomized) with `benchmarks.collect` (skipped when the
   data directory already holds them);
2. load the frozen backbone (`--backbone DIR`), or train it with `benchmarks.train_backbone`;
3. train the base (pi05_mini_base); then from the trained base, with the frame params and
   normalisation fitted on the training split before the base was trained: the graft
   (pi05_mini_graft: graft-only warmup, then full fine-tuning, p_drop 0.1, output projections at
   1e-2) and the fair base (pi05_mini_base_fair: the same number of further steps on the same data);
4. evaluate fair base, graft, bank-off and bank-shuffle on Clean and Randomized over the first
   `num_seeds` committed seeds; 5. print the paper-style table and write benchmarks/results/<run>/
   report.md (with per-stage wall/CPU seconds and a plain verdict on graft vs base), results.json,
   ablations.png and episode.rrd (rerun, optional).

The defaults are sized for <= 15 min on a quiet 2-core CPU (the report's stage table gives wall
and CPU seconds per stage). At this size the comparison is small: with 20 seeds per config a
binomial SE is up to 11 points, so the report states whether graft and base are separated (pooled
two-proportion SE) rather than reading a difference into noise.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import resource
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
    episodes: int = 24  # scripted demonstrations per task per config (~23 frames each on touch_top)
    data_dir: str = "data/demo"
    max_frames: int | None = None  # training frames kept (None: all)
    backbone: str = "benchmarks/assets/minirecon_cpu"  # MiniRecon checkpoint; trained here when missing
    backbone_preset: str = "cpu"  # benchmarks.train_backbone preset used when it must be trained
    base_steps: int = 160  # = graft_steps: the fair base then reuses the base's compiled step
    graft_steps: int = 160
    graft_warmup_steps: int = 32
    batch_size: int = 12
    num_seeds: int = 20  # evaluation seeds per task per config (all of the committed list)
    num_steps: int = 5  # sampler (Euler) steps at evaluation
    n_exec: int = 12  # executed prefix of each predicted chunk (horizon 16)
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
            a,
            episodes=4,
            base_steps=20,
            graft_steps=20,
            graft_warmup_steps=5,
            batch_size=8,
            num_seeds=2,
            num_steps=4,
            backbone=a.backbone if has_bb else os.path.join("runs", a.run, "backbone_smoke"),
            backbone_preset=a.backbone_preset if has_bb else "smoke",
            data_dir=f"{a.data_dir}_fast",
        )
    clock = StageClock()
    runs = os.path.join("runs", a.run)
    out_dir = os.path.join(ROOT, "benchmarks", "results", a.run)
    _enable_compile_cache(os.path.join("runs", "jax_cache"))

    with clock.stage("collect"):
        _collect(a)
    with clock.stage("backbone"):
        _backbone(a)
        from graft_jax.backbone import load_backbone

        backbone = load_backbone(a.backbone)
    with clock.stage("load_frames"):
        data = T.DataConfig(root=a.data_dir, tasks=a.tasks, configs=a.configs, max_frames=a.max_frames)
        frames = T.load_frames(data, horizon=policy.host_config("pi05_mini").horizon)
    print(f"training frames: {len(frames['state'])}")
    common = dict(runs_dir=runs, data=data, batch_size=a.batch_size, overwrite=True)
    def stage_config(preset: str, exp_name: str, steps: int, **kw):
        """A training preset run for `steps` updates on the demo's data, its schedule fitted to them."""
        cfg = T.get_preset(preset)
        return dataclasses.replace(cfg, exp_name=exp_name, steps=steps, **common, **kw,
                                   optimizer=_schedule(cfg.optimizer, steps))

    with clock.stage("train_base"):
        b = T.train(stage_config("pi05_mini_base", "base", a.base_steps), frames)
    with clock.stage("taps"):  # the frozen backbone runs once per training frame
        taps = policy.precompute_taps(backbone, frames["rgb"])
    with clock.stage("train_graft"):
        g_cfg = stage_config("pi05_mini_graft", "graft", a.graft_steps, init_from=b["run_dir"],
                             graft_warmup_steps=a.graft_warmup_steps, backbone=a.backbone)
        g = T.train(g_cfg, frames, backbone=backbone, taps=taps)
    with clock.stage("train_fair_base"):
        f_cfg = stage_config("pi05_mini_base_fair", "base_fair", a.graft_steps, init_from=b["run_dir"])
        f = T.train(f_cfg, frames)
    n_frames = len(frames["state"])
    del frames, taps

    raw = {}
    ev = dict(num_seeds=a.num_seeds, num_steps=a.num_steps, n_exec=a.n_exec)
    os.makedirs(out_dir, exist_ok=True)
    rrd = os.path.join(out_dir, "episode.rrd")
    record = a.record and rerun_available()
    if a.record and not record:
        print("rerun is not installed: skipping episode.rrd (pip install rerun-sdk)")
    with clock.stage("eval_base"):
        raw["base"] = E.evaluate(E.load_policy(f["run_dir"]), "base", a.tasks, a.configs, **ev)
    pol = E.load_policy(g["run_dir"], backbone=backbone)
    for mode in ("graft", "bank_off", "bank_shuffle"):
        with clock.stage(f"eval_{mode}"):
            rec = rrd if record and mode == "graft" else None
            raw[mode] = E.evaluate(pol, mode, a.tasks, a.configs, record_to=rec, **ev)
    if record and os.path.exists(rrd):
        print(f"episode.rrd: {os.path.getsize(rrd) / 1e6:.1f} MB")

    summary = report.summarize_all(raw)
    info = {
        "title": f"spatial-graft demo ({', '.join(a.tasks)})",
        "command": "python -m benchmarks.demo " + " ".join(sys.argv[1:]),
        "args": dataclasses.asdict(a),
        "training_frames": n_frames,
        "final_loss": {k: _last(r["losses"]) for k, r in (("base", b), ("graft", g), ("base_fair", f))},
        "invariant": g["invariant"],
        "base": "fair base (the base continued for the graft's steps)",
        "episode_rrd": os.path.relpath(rrd, ROOT) if record else None,
        "verdict": verdict(summary),
        "stages": clock.rows,
        "total_wall_s": round(clock.total_wall(), 1),
        "total_cpu_s": round(clock.total_cpu(), 1),
        "machine": _machine(),
    }
    paths = write_outputs(out_dir, raw, info)
    print()
    print(report.table_markdown(summary))
    print()
    print(info["verdict"])
    print()
    print(stage_table(clock.rows))
    print(f"\nreport: {paths['report']}")
    return {"paths": paths, "summary": summary, "stages": clock.rows}


def verdict(summary: dict) -> str:
    """Plain words on graft vs base per config: separated only when |delta| >= 2 SE of the difference.

    The SE is the pooled two-proportion one per task (sqrt(p (1 - p) (1/n_g + 1/n_b)), p pooled over
    both arms), averaged over tasks as the table's averages are: unlike the plug-in binomial SE it is
    not 0 when one arm sits at 0% or 100%.
    """
    modes = summary["modes"]
    if "base" not in modes or "graft" not in modes:
        return "no base/graft pair evaluated"
    out = []
    for cfg in report.CONFIGS:
        if cfg not in modes["graft"] or cfg not in modes["base"]:
            continue
        g, b = modes["graft"][cfg], modes["base"][cfg]
        d = g["avg"] - b["avg"]
        var = 0.0
        for task, tg in g["per_task"].items():
            tb = b["per_task"][task]
            p = (tg["successes"] + tb["successes"]) / (tg["n"] + tb["n"])
            var += (100.0**2) * p * (1.0 - p) * (1.0 / tg["n"] + 1.0 / tb["n"])
        se = math.sqrt(var) / len(g["per_task"])
        n = sum(t["n"] for t in g["per_task"].values())
        if se == 0.0:
            word = "not separated (both arms at the same bound, 0% or 100%)"
        elif abs(d) >= 2.0 * se:
            word = f"separated ({'graft above' if d > 0 else 'graft below'} base by more than 2 SE)"
        else:
            word = "not separated (|difference| < 2 SE): this run cannot tell graft from base"
        out.append(
            f"- {cfg}: graft - base = {d:+.1f} points, pooled SE of the difference {se:.1f} "
            f"(n = {n} episodes per arm): {word}."
        )
    return "\n".join(out)


def write_outputs(out_dir: str, raw: dict, info: dict) -> dict[str, str]:
    """report.write_report (results.json, report.md, ablations.png) plus the demo's own sections:
    the verdict and the stage table go to the end of report.md and into results.json's info."""
    extra = {k: info[k] for k in ("verdict", "stages") if k in info}
    paths = report.write_report(out_dir, raw, {k: v for k, v in info.items() if k not in extra})
    with open(paths["results"]) as fh:
        res = json.load(fh)
    res["info"].update(extra)
    with open(paths["results"], "w") as fh:
        json.dump(res, fh, indent=1)
    with open(paths["report"], "a") as fh:
        fh.write("\n## Verdict (graft vs base)\n\n" + extra.get("verdict", "") + "\n")
        if "stages" in extra:
            cpu = sum(r["cpu_s"] for r in extra["stages"])
            fh.write(
                "\n## Stages (seconds)\n\n" + stage_table(extra["stages"]) + "\n\n"
                "CPU seconds are user + sys of the demo and its subprocesses. A quiet 2-core machine needs "
                f"about CPU / 2 = {cpu / 120:.1f} min for the parallel XLA work; compiles and Python use one "
                "core, so expect somewhat more. The wall column is this run's (`machine` above: its load).\n"
            )
    return paths


def stage_table(rows: list[dict]) -> str:
    """Markdown table of StageClock rows with a total line."""
    lines = ["| stage | wall s | cpu s |", "|---|---|---|"]
    lines += [f"| {r['stage']} | {r['wall_s']:.0f} | {r['cpu_s']:.0f} |" for r in rows]
    lines.append(f"| total | {sum(r['wall_s'] for r in rows):.0f} | {sum(r['cpu_s'] for r in rows):.0f} |")
    return "\n".join(lines)


class StageClock:
    """Wall and CPU seconds (user + sys of this process and its finished subprocesses) per stage."""

    def __init__(self):
        self.rows: list[dict] = []

    @contextlib.contextmanager
    def stage(self, name: str):
        w0, c0 = time.perf_counter(), _cpu_s()
        print(f"== {name}", flush=True)
        yield
        row = {"stage": name, "wall_s": round(time.perf_counter() - w0, 1), "cpu_s": round(_cpu_s() - c0, 1)}
        self.rows.append(row)
        print(f"== {name}: wall {row['wall_s']:.0f} s, cpu {row['cpu_s']:.0f} s", flush=True)

    def total_wall(self) -> float:
        return sum(r["wall_s"] for r in self.rows)

    def total_cpu(self) -> float:
        return sum(r["cpu_s"] for r in self.rows)


def _cpu_s() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def _machine() -> str:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return f"{os.cpu_count()} CPUs, load average at the end {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}"


def _last(losses: dict) -> float | None:
    return round(float(losses[max(losses)]), 4) if losses else None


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
            shards = -(-a.episodes // 16)  # equal shards of <= 16 worlds: one compiled batch shape
            cmd = ["-m", "benchmarks.collect", "--task", task, "--config", config, "--out", out]
            _run(
                [
                    sys.executable,
                    *cmd,
                    "--episodes",
                    str(a.episodes),
                    "--batch",
                    str(-(-a.episodes // shards)),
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
    """Persistent XLA cache: a second `make demo` skips most compiles (and the fair base reuses the
    base's train step when their schedules match)."""
    import jax

    jax.config.update("jax_compilation_cache_dir", os.path.abspath(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


def main() -> None:
    import tyro

    run_demo(tyro.cli(DemoArgs))


if __name__ == "__main__":
    main()
