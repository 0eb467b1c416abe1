"""`make experiment`: the paper's protocol on our suite: graft vs a fair base from one trained base.

    python -m benchmarks.run.experiment cpu      # 2-core CPU, resumable (run it again after a kill)
    python -m benchmarks.run.experiment gpu      # one GPU
    python -m benchmarks.run.experiment gpu_taught --eval-only --seeds 5000000:30   # shipped GPU arms, CPU
    python -m benchmarks.run.experiment cpu --seeds 5000000:100   # check the result on other seeds
    python -m benchmarks.run.experiment cpu --train-only base &   # the fair base on the free core, beside:
    python -m benchmarks.run.experiment cpu                       # ... which keeps it and trains the graft
    python -m benchmarks.run.experiment cpu --modes base &   # or split it: the fair base and its evaluation,
    python -m benchmarks.run.experiment cpu --modes graft bank_off bank_shuffle  # beside the graft's; then
    python -m benchmarks.run.experiment cpu                  # the whole run keeps every stage, reports

From the base at `--base` (default: the shipped benchmarks/assets/dit_mini_base, post-trained on the
suite as the paper's WAM hosts are; point it at a generic base for the paper's pi0.5 protocol), the
graft (graft-only warmup, then full fine-tuning, p_drop 0.1) and the fair base (the base continued)
train for the same steps on the same data; then base, graft, bank-off (the trained graft with zero
banks) and bank-shuffle (another episode's banks) are evaluated on the same seeds (default: the test
range of benchmarks.tasks.seeds, which nothing is tuned on). Writes benchmarks/results/<run>/:
report.md (the paper-style table, per task, the claims checked), results.json, ablations.png.
Every stage is kept on disk: a finished training run or evaluated mode is not redone. An evaluation (and the
diagnostics) is kept only for the same seeds, settings and weights (the checkpoint's fingerprint), so results
committed beside a fresh clone's own training are recomputed, never reused.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import platform
import resource
import sys
import time
from typing import Literal

import jax
import numpy as np
import tyro

from benchmarks import policy
from benchmarks.analysis import diagnostics, report
from benchmarks.analysis.record import rerun_available
from benchmarks.data.fileio import write_json
from benchmarks.run import evaluate as E
from benchmarks.run import train as T
from benchmarks.run.base_asset import ASSET, SUITE_EPISODES, collect_suite
from benchmarks.tasks.seeds import TEST_SEEDS, VALIDATION_SEEDS
from graft_jax.backbone import load_backbone
from graft_jax.config import config_from_dict, config_to_dict
from graft_jax.modes import MODES, Mode
from graft_jax.train import CheckpointManager, fingerprint
from hosts import GraftOverrides, HostOverrides, family_name

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@dataclasses.dataclass(frozen=True)
class ExperimentArgs:
    run: str = "experiment_cpu"  # results: benchmarks/results/<run>/, checkpoints: runs/<run>/
    results_dir: str | None = None  # None: benchmarks/results/<run>/ (the GPU script keeps them under runs/)
    base: str = ASSET  # the trained base both arms start from (a benchmarks.run.train run dir)
    data: T.DataConfig = T.SUITE_DATA
    episodes: int = SUITE_EPISODES  # demonstrations per task per config (the base's), collected when missing
    backbone: str = "benchmarks/assets/minirecon_cpu"
    steps: int = 600  # training steps of each arm (graft and fair base)
    # the graft arm's switches (hosts.GraftOverrides): 100 of its steps train the graft alone
    graft: GraftOverrides = GraftOverrides(warmup_steps=100)
    batch_size: int = 32
    # the batch's gradient over this many slices (TrainConfig.microbatches); None: the arm's preset's, or
    # 1 where that would differentiate a conv stem in a loop (benchmarks.run.train.conv_stem_in_loop)
    microbatches: int | None = None
    peak_lr: float = 3e-4
    # "graft_only": the graft alone trains, the host frozen for the whole run (the paper's Fast-WAM recipe)
    finetune: Literal["full", "graft_only"] = "full"
    eval_tasks: tuple[str, ...] | None = None  # None: every task of the data
    seeds: str = TEST_SEEDS  # "committed" or "START:COUNT" (benchmarks.tasks.seeds)
    num_steps: int = 10  # sampler (Euler) steps at evaluation
    n_exec: int = 12  # executed prefix of each 16-action chunk
    modes: tuple[Mode, ...] = MODES  # evaluated (and the arms they need trained); the report shows these
    dtype: str = "float32"
    # worlds per collection rollout: the evaluation's CPU batch (evaluate.MAX_WORLDS); they share compiles
    collect_batch: int = 10
    # benchmarks.analysis.diagnostics of the trained graft (probe, ||Delta||/||H||, attention on the target)
    # on these seeds (validation: never the test range); None skips them.
    diagnostics_seeds: str | None = VALIDATION_SEEDS
    record: bool = False  # episode.rrd of the first graft episode (rerun-sdk, optional)
    # the wall budget of this run, in minutes, that the report's stage table checks its total against
    budget_min: float | None = None
    # Train this one arm and stop: run `--train-only base` on the free core beside the full experiment,
    # which then finds that arm finished (the same TrainConfig) and keeps it.
    train_only: Literal["graft", "base"] | None = None
    # Train nothing: evaluate the shipped assets of this run's arms (benchmarks/assets/<run>_graft and
    # <run>_base_fair, which benchmarks/gpu/experiment.sh exports), e.g. on other seeds on a CPU. Results go
    # to benchmarks/results/<run>/eval_only_<seeds>/ unless --results-dir says otherwise; no diagnostics
    # (an asset keeps one checkpoint, not the Delta/H curve's four).
    eval_only: bool = False


# the three selection switches together (issue 38, step 2): log gain from 10 under a clamp of 100, keys-only
# centring, the graft's learning rate 10x (benchmarks.run.ablate's `selection` arms)
SELECTION = {"logit_gain_param": "log", "logit_gain_init": 10.0, "logit_gain_max": 100.0, "center": "keys",
             "lr_scale": 10.0}
GPU = dict(steps=3000, batch_size=128, microbatches=1, budget_min=25)


PRESETS = {
    "cpu": ("2-core CPU (<= 3 h, resumable): 5 tasks x 2 configs x 100 test seeds.",
            ExperimentArgs(budget_min=180)),
    "gpu": (
        "one GPU (<= 25 min): 5 tasks x 2 configs x 100 test seeds, longer training.",
        ExperimentArgs(run="experiment_gpu", graft=GraftOverrides(warmup_steps=300), **GPU),
    ),
    "gpu_taught": (
        "the gpu preset with the graft taught to select (the validation arm selection_attention_loss: "
        "SELECTION and the 0.1 attention loss); its arms are shipped (--eval-only).",
        ExperimentArgs(run="experiment_gpu_taught",
                       graft=GraftOverrides(warmup_steps=300, attention_loss=0.1, **SELECTION), **GPU),
    ),
    "gpu_geometry": (
        "gpu_taught on a suite where geometry decides (issue 38, step 3): its Randomized is the probe config "
        "randomized_geometry (camera moved 12 cm / 12 deg, fovy 45 +- 8 deg, table +- 5 cm per episode).",
        ExperimentArgs(run="experiment_gpu_geometry",
                       data=dataclasses.replace(T.SUITE_DATA, configs=("clean", "randomized_geometry")),
                       graft=GraftOverrides(warmup_steps=300, attention_loss=0.1, **SELECTION), **GPU),
    ),
    "validation": (
        "the CPU protocol on the validation seeds: where recipe choices are made.",
        ExperimentArgs(run="experiment_validation", seeds=VALIDATION_SEEDS),
    ),
}


def arm_of(mode: Mode) -> str:
    """The trained arm an evaluated mode runs: the fair base for base, the graft for every other mode."""
    return "base" if mode == "base" else "graft"


def run_experiment(a: ExperimentArgs, clock=None, command: str | None = None) -> dict:
    """Train both arms (kept when finished), evaluate every mode (kept), write the report."""
    if a.eval_only:
        return evaluate_assets(a, clock, command)
    if not os.path.isdir(os.path.join(a.base, "checkpoints")):
        raise FileNotFoundError(
            f"base: no trained base at {a.base!r}; build the shipped one with "
            "`python -m benchmarks.run.base_asset cpu` (hours, in the background) or pass --base RUN_DIR"
        )
    if a.data.max_frames is None:  # both arms train on the same steps x batch frames, each seen once, so the
        a = dataclasses.replace(  # frozen taps are computed for no frame that no arm trains on
            a, data=dataclasses.replace(a.data, max_frames=a.steps * a.batch_size))
    runs = os.path.join("runs", a.run)
    arms = {
        "graft": _arm(a, "mini_graft", "graft", runs, graft=a.graft, backbone=a.backbone, finetune=a.finetune,
                      keep=4),  # 4 points of the Delta/H curve
        "base": _arm(a, "mini_base_fair", "base_fair", runs),
    }
    clock = clock or StageClock()
    _enable_compile_cache(os.path.join("runs", "jax_cache"))
    out_dir = a.results_dir or os.path.join(ROOT, "benchmarks", "results", a.run)
    os.makedirs(out_dir, exist_ok=True)
    with clock.stage("collect"):
        collect_suite(a.data.root, a.data.tasks, a.data.configs, a.episodes, a.collect_batch)
    tasks = a.eval_tasks or a.data.tasks
    # the arms to train: --train-only's, else those the evaluated modes need (base: the fair base; every other
    # mode: the graft), so `--modes base` beside `--modes graft bank_off` splits an experiment over two cores
    wanted = {a.train_only} if a.train_only else {arm_of(m) for m in a.modes}
    compiling = _precompile_evaluation(a, {n: arms[n] for n in wanted}, tasks, out_dir)
    frames = None  # read only when an arm is left to train: an evaluation-only call starts evaluating
    if not all(_finished(arms[n]) for n in wanted):
        with clock.stage("load_frames"):
            horizon = max(cfg.host_config().horizon for cfg in arms.values())  # every arm's chunks
            frames = T.load_frames(a.data, horizon=horizon)
        print(f"training frames: {len(frames['state'])}")
    backbone = load_backbone(a.backbone)
    trained = {}
    for name, cfg in arms.items():
        if name not in wanted:
            continue
        if _finished(cfg):
            trained[name] = cfg.run_dir
            continue
        kw = {}
        if name == "graft":
            with clock.stage("taps"):  # the frozen backbone runs once per training frame
                # on disk under the run, memory-mapped: out of the process, and kept for a resumed arm
                taps = policy.precompute_taps(backbone, frames["rgb"], cache=os.path.join(runs, "graft_taps"))
                kw = {"backbone": backbone, "taps": taps}
        with clock.stage(f"train_{name}"):
            trained[name] = _train_once(cfg, frames, **kw)
        kw = {}
    del frames
    if a.train_only:
        print(f"trained {a.train_only}: {trained[a.train_only]} (--train-only: no evaluation)")
        return {"runs": trained}
    if compiling is not None:
        with clock.stage("sim_compile"):  # what is left of it: the diagnostics and evaluations use it
            compiling.join()
    diag = _diagnostics(a, trained["graft"], tasks, out_dir, clock) if "graft" in trained else None
    base = f"{a.base}, continued for {a.steps} steps on the same data (the fair base)"
    return _evaluate_and_report(a, trained, tasks, out_dir, backbone, clock, command, diag, base)


def evaluate_assets(a: ExperimentArgs, clock=None, command: str | None = None) -> dict:
    """--eval-only: the modes of a's run evaluated from its shipped assets, nothing trained or collected."""
    arms = {"graft": os.path.join(ROOT, "benchmarks", "assets", f"{a.run}_graft"),
            "base": os.path.join(ROOT, "benchmarks", "assets", f"{a.run}_base_fair")}
    trained = {n: d for n, d in arms.items() if n in {arm_of(m) for m in a.modes}}
    for name, run_dir in trained.items():
        if not os.path.isdir(os.path.join(run_dir, "checkpoints")):
            raise FileNotFoundError(
                f"eval_only: no shipped {name} arm of run {a.run!r} at {os.path.relpath(run_dir, ROOT)!r}; "
                "benchmarks/gpu/experiment.sh exports both arms (runs/<run>/assets) to ship there")
    clock = clock or StageClock()
    _enable_compile_cache(os.path.join("runs", "jax_cache"))
    out_dir = a.results_dir or os.path.join(ROOT, "benchmarks", "results", a.run,
                                            "eval_only_" + a.seeds.replace(":", "_"))
    os.makedirs(out_dir, exist_ok=True)
    tasks = a.eval_tasks or a.data.tasks
    # the graft's own backbone (the base's modes need none); the GPU preset's wall budget is not this run's
    backbone = load_backbone(_meta(trained["graft"])["config"]["backbone"]) if "graft" in trained else None
    a = dataclasses.replace(a, budget_min=None)
    base = (f"the shipped fair base {os.path.relpath(arms['base'], ROOT)} (trained: its base.json), "
            "evaluated as stored (bf16 host weights)")
    return _evaluate_and_report(a, trained, tasks, out_dir, backbone, clock, command, None, base)


def _evaluate_and_report(a: ExperimentArgs, trained: dict, tasks, out_dir: str, backbone, clock,
                         command: str | None, diag: dict | None, base: str) -> dict:
    """Every mode of a evaluated from the trained run dirs (kept), then the report under out_dir."""
    raw = {}
    record_to = None
    if a.record:
        record_to = os.path.join(out_dir, "episode.rrd") if rerun_available() else None
        if record_to is None:
            print("rerun is not installed: skipping episode.rrd (pip install rerun-sdk)")
    ev = dict(seeds=a.seeds, num_steps=a.num_steps, n_exec=a.n_exec)
    for mode in a.modes:
        run_dir = trained[arm_of(mode)]
        raw[mode] = evaluate_kept(os.path.join(out_dir, f"eval_{mode}.json"), run_dir, mode, tasks,
                                  a.data.configs, ev, clock, f"eval_{mode}", backbone=backbone,
                                  record_to=record_to if mode == "graft" else None)
    summary = report.summarize_all(raw)
    info = {
        "title": f"spatial-graft experiment ({a.run})",
        "command": command or "python -m benchmarks.run.experiment " + " ".join(sys.argv[1:]),
        "args": dataclasses.asdict(a),
        "base": base,
        "seeds": a.seeds,
        "seed_ranges": (f"evaluated on {a.seeds}; recipe choices are made on the validation range "
                        f"{VALIDATION_SEEDS}, never on the test range {TEST_SEEDS} (benchmarks.tasks.seeds)"),
        "machine": _machine(),
    }
    if record_to:
        info["episode_rrd"] = os.path.relpath(record_to, ROOT)
    if diag is not None:
        info["diagnostics"] = diagnostics_markdown(diag)
    info |= {"verdict": report.verdict(summary), "stages": clock.rows,
             "total_wall_s": round(clock.total_wall(), 1), "total_cpu_s": round(clock.total_cpu(), 1)}
    if a.budget_min is not None:
        info["budget_min"] = a.budget_min
    paths = write_outputs(out_dir, raw, info)
    print(report.table_markdown(summary))
    print(report.claims_markdown(report.claims(summary)))
    print(info["verdict"])
    print(report.stage_table(clock.rows))
    print(f"report: {paths['report']}")
    return {"paths": paths, "summary": summary, "raw": raw, "runs": trained}


def _precompile_evaluation(a: ExperimentArgs, arms: dict, tasks, out_dir: str):
    """E.precompile_env_fns of every evaluated task/config, in a thread started before training: the
    simulator's compiles (tens of seconds a pair, single-threaded on the CPU) overlap the training stages
    instead of stalling the first evaluation. arms: those this run trains. None (nothing to compile) for
    --train-only or when those arms are trained and every mode has a kept evaluation file."""
    done = all(_finished(cfg) for cfg in arms.values()) and all(
        os.path.exists(os.path.join(out_dir, f"eval_{m}.json")) for m in a.modes)
    if a.train_only or done:
        return None
    host = next(iter(arms.values())).host_config()  # both arms are the base's host: one image size
    pairs = [(t, c) for c in a.data.configs for t in tasks]
    return E.precompile_env_fns(pairs, a.seeds, tuple(host.image_hw))


def evaluate_kept(path: str, run_dir: str, mode: str, tasks, configs, ev: dict, clock, stage: str,
                  backbone=None, record_to: str | None = None, recipe: dict | None = None) -> dict:
    """E.evaluate of run_dir in `mode` with settings ev (seeds, num_steps, n_exec), kept in path.

    A kept evaluation must be of these seeds and settings and of these very weights: a retrained arm (or a
    fresh clone's new training next to committed results) is evaluated again. A kill mid-mode keeps its
    finished task/config pairs in path.partial (resumed here); path, which reports read, appears only once
    the mode is complete. backbone: the loaded one of run_dir's graft (None: load_policy loads its own).
    recipe: the trained arm's TrainConfig (config_to_dict), kept in the file's key: what lets
    kept_evaluation reuse the file where the weights are gone (benchmarks.run.ablate, across checkouts).
    """
    key = _eval_key(ev, tasks, configs, recipe) | {"checkpoint": fingerprint(_meta(run_dir))}
    if os.path.exists(path):
        with open(path) as fh:
            saved = json.load(fh)
        if _kept_key(saved) == key:
            return saved["raw"]
    with clock.stage(stage):
        pol = policy.load_policy(run_dir, backbone=backbone if mode != "base" else None)
        raw = E.evaluate(pol, mode, tasks, configs, record_to=record_to, partial=f"{path}.partial", **ev)
    write_json(path, {"eval": key, "raw": raw})
    os.remove(f"{path}.partial")
    return raw


def kept_evaluation(path: str, tasks, configs, ev: dict, recipe: dict) -> dict | None:
    """The raw result kept in path by evaluate_kept for these settings and this recipe, whatever the weights'
    fingerprint (None if there is none): for a checkout that no longer holds the weights it was made from.
    The file still names their fingerprint."""
    if not os.path.exists(path):
        return None
    with open(path) as fh:
        saved = json.load(fh)
    key = _kept_key(saved)
    same = key.pop("checkpoint", None) is not None and key == _eval_key(ev, tasks, configs, recipe)
    return saved["raw"] if same else None


def _kept_key(saved: dict) -> dict:
    """A kept file's eval key, its recipe read back as today's TrainConfig: a field added since the file was
    written takes its default, which is what that run ran (TrainConfig.ADDED_FIELDS); unreadable: as is."""
    key = dict(saved.get("eval", {}))
    if isinstance(key.get("recipe"), dict):
        try:
            cfg = config_from_dict(T.TrainConfig, key["recipe"])
        except (ValueError, TypeError):
            return key
        key["recipe"] = json.loads(json.dumps(config_to_dict(cfg)))
    return key


def _eval_key(ev: dict, tasks, configs, recipe: dict | None) -> dict:
    key = {**ev, "tasks": list(tasks), "configs": list(configs)}
    return key if recipe is None else key | {"recipe": recipe}


def _diagnostics(a: ExperimentArgs, graft_run: str, tasks, out_dir: str, clock) -> dict | None:
    """benchmarks.analysis.diagnostics of the trained graft, kept in out_dir/diagnostics.json (+ .png)."""
    if not a.diagnostics_seeds:
        return None

    path = os.path.join(out_dir, "diagnostics.json")
    if os.path.exists(path):
        with open(path) as fh:
            diag = json.load(fh)
        if (diag.get("seeds") == a.diagnostics_seeds and diag.get("tasks") == list(tasks)
                and diag.get("checkpoint") == fingerprint(_meta(graft_run))):
            return diag
    with clock.stage("diagnostics"):
        return diagnostics.run(graft_run, path, tasks=tasks, configs=a.data.configs,
                               seeds=a.diagnostics_seeds, num_steps=a.num_steps,
                               command=f"benchmarks.run.experiment ({a.run})")


def diagnostics_markdown(diag: dict) -> str:
    """The three diagnostics in a few lines of report.md (the numbers of diagnostics.json)."""
    ro, dr, at = diag["readout"], diag["delta_ratio"], diag["attention"]
    lines = [f"On {diag['frames']} reset frames of the validation seeds {diag['seeds']} "
             f"(diagnostics.json, diagnostics.png):",
             f"- linear probe of target - end effector (held-out R^2): bank tokens {ro['bank']['r2']:.3f}, "
             f"host prefix outputs {ro['prefix_out']['r2']:.3f}, "
             f"prefix embeddings {ro['prefix_embed']['r2']:.3f}."]
    curve = "; ".join(f"step {s}: " + ", ".join(f"{r:.3f}" for r in v) for s, v in dr["ratio"].items())
    lines.append(f"- ||Delta||/||H|| per grafted block {dr['blocks']}: {curve} ({dr['note']}).")
    if at["mass_3x3"] is not None:
        m3 = np.mean(at["mass_3x3"], axis=1)
        ent = np.mean(at["entropy"], axis=1)
        lines.append(
            f"- primary-view attention (step {at['step']}, {at['frames_in_view']} frames with the target in "
            f"view), per block, mean over heads: mass on the target's 3x3 cells "
            + ", ".join(f"{x:.3f}" for x in m3) + f" vs uniform {at['uniform_3x3']:.3f}; entropy "
            + ", ".join(f"{x:.2f}" for x in ent) + f" vs ln P = {at['entropy_max']:.2f} nats.")
    return "\n".join(lines)


def _arm(a: ExperimentArgs, recipe: str, name: str, runs: str, **kw) -> T.TrainConfig:
    """One arm: the recipe's preset of the base's host family (`{family}_{recipe}`, e.g. dit_mini_graft) on
    the base's host (grafted for the graft arm: the same host and host overrides), a's steps and data."""
    base_host, overrides = _base_host(a.base)
    cfg = T.get_preset(f"{family_name(base_host)}_{recipe}")
    host = base_host.removesuffix("_base") if name == "graft" else base_host  # the same host, grafted
    warm = min(cfg.optimizer.warmup_steps, a.steps // 10)
    opt = dataclasses.replace(cfg.optimizer, peak_lr=a.peak_lr, warmup_steps=warm, decay_steps=a.steps,
                              decay_lr=a.peak_lr / 10)
    arm = dataclasses.replace(cfg, host=host, host_overrides=overrides, exp_name=name, runs_dir=runs,
                              data=a.data, steps=a.steps, batch_size=a.batch_size,
                              microbatches=a.microbatches or cfg.microbatches, init_from=a.base,
                              optimizer=opt, dtype=a.dtype, save_interval=max(a.steps // 4, 1), **kw)
    if a.microbatches is None and T.conv_stem_in_loop(arm):  # slices would be ~7x slower
        arm = dataclasses.replace(arm, microbatches=1)
    return arm


def _base_host(base: str) -> tuple[str, HostOverrides]:
    """The host preset name and host overrides of the base's TrainConfig (older runs: none)."""
    cfg = _meta(base)["config"]
    overrides = cfg.get("host_overrides")
    return cfg["host"], HostOverrides() if overrides is None else config_from_dict(HostOverrides, overrides)


def _meta(run_dir: str) -> dict:
    """The meta of a benchmarks.run.train run's latest checkpoint."""
    return CheckpointManager(os.path.join(run_dir, "checkpoints")).read_meta()


def _finished(cfg: T.TrainConfig) -> bool:
    ckpt = os.path.join(cfg.run_dir, "checkpoints")
    return os.path.isdir(ckpt) and CheckpointManager(ckpt).latest_step() == cfg.steps


def _train_once(cfg: T.TrainConfig, frames, **kw) -> str:
    """The run dir of cfg, trained to its last step (resumed when a kill left it part-way)."""
    if not _finished(cfg):
        resume = os.path.isdir(os.path.join(cfg.run_dir, "checkpoints"))
        T.train(dataclasses.replace(cfg, resume=resume, overwrite=False), frames, **kw)
    return cfg.run_dir


def write_outputs(out_dir: str, raw: dict, info: dict) -> dict[str, str]:
    """report.write_report (results.json, report.md, ablations.png) with the experiment's own sections:
    the verdict, the diagnostics and the stage table end report.md and join results.json's info."""
    extra = {k: info[k] for k in ("verdict", "stages", "diagnostics", "budget_min") if k in info}
    sections = [("Verdict (graft vs base)", extra.get("verdict", ""))]
    if "diagnostics" in extra:
        sections.append(("Diagnostics of the trained graft", extra["diagnostics"]))
    if "stages" in extra:
        cpu = sum(r["cpu_s"] for r in extra["stages"])
        sections.append((
            "Stages (seconds)",
            report.stage_table(extra["stages"]) + "\n\n"
            + budget_line(extra["stages"], extra.get("budget_min")) +
            "CPU seconds are user + sys of the run's threads. A quiet 2-core machine needs "
            f"about CPU / 2 = {cpu / 120:.1f} min for the parallel XLA work; compiles and Python use one "
            "core, so expect somewhat more. The wall column is this run's (`machine` above: its load).",
        ))
    return report.write_report(
        out_dir, raw, {k: v for k, v in info.items() if k not in extra}, sections=sections, extra_info=extra
    )


def budget_line(rows: list[dict], budget_min: float | None) -> str:
    """Whether this run's stages fit its wall budget, in words ('' without a budget)."""
    if budget_min is None:
        return ""
    total = sum(r["wall_s"] for r in rows) / 60
    verdict = "within it" if total <= budget_min else f"over it by {total - budget_min:.1f} min"
    return f"**Budget: {budget_min:g} min of wall; these stages took {total:.1f} min, {verdict}.** "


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


def _enable_compile_cache(path: str) -> None:
    """Persistent XLA cache: a second run skips most compiles."""
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


def _machine() -> str:
    d = jax.devices()[0]
    load = os.getloadavg()
    return (f"{platform.node() or 'host'}: {os.cpu_count()} CPUs, {d.platform} {d.device_kind}, "
            f"load average at the end {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}")


def main() -> None:
    run_experiment(tyro.extras.overridable_config_cli(PRESETS))


if __name__ == "__main__":
    main()
