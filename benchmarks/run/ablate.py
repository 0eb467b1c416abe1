"""The ablations of the paper's Fig. ablations, and a few of ours, as one resumable sweep.

    setsid nohup python -m benchmarks.run.ablate cpu > ablate.log 2>&1 &   # 2-core CPU, 3 tasks, background
    python -m benchmarks.run.ablate cpu --shard 0/2 &   # a job a core, with:
    python -m benchmarks.run.ablate cpu --shard 1/2
    python -m benchmarks.run.ablate gpu                                     # one GPU, the whole suite
    python -m benchmarks.run.ablate cpu --arms graft no_dropout fair_base --experiment.seeds 5000000:30

Every trained arm is benchmarks.run.experiment's graft recipe with one switch changed (`ARMS`), trained from
the same base on the same frames for the same steps into runs/<run>/<arm>; evaluation-only arms (bank-off,
bank-shuffle, the sampler's step count) re-evaluate the reference graft. All arms are evaluated on the same
seeds (default: the first seeds of the test range, as `make experiment`'s). Writes benchmarks/results/<run>/:
eval_<arm>.json, results.json, report.md (the table and a reading of it: what the geometry buys against what
the features buy) and ablations.png (each arm's success minus the reference's, pooled-SE error bars, Clean
and Randomized, as the paper's Fig. ablations (b); and the paired goal-error difference in cm).

Resumable: a finished arm is never retrained (its last checkpoint is the recipe's last step) and a kept
evaluation is reused while its seeds, settings and weights are the same (experiment.evaluate_kept). The eval
files also keep the trained arm's recipe (its TrainConfig), so a checkout without runs/ (a new session's)
keeps every arm whose evaluations are committed and trains only the others (experiment.kept_evaluation).
`--shard I/N` trains and evaluates every N-th arm from the I-th, so arms run as independent jobs; each arm
is evaluated as soon as it is trained, so an interrupted sweep keeps every finished arm's result; the
report is written by whichever process finds every arm evaluated. One XLA compile per distinct step: the
persistent compilation cache (runs/jax_cache) serves arms whose traced computation is the same (another
backbone of the same tap shapes, the random-init backbone) from the first one's compile.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import math
import os
import sys
from typing import Any

import numpy as np
import tyro

from benchmarks import policy
from benchmarks.analysis import report
from benchmarks.data.fileio import write_json, write_text
from benchmarks.run import train as T
from benchmarks.run.base_asset import collect_suite
from benchmarks.run.demo import DEMO_TASKS
from benchmarks.run.experiment import (
    ROOT,
    SELECTION,
    ExperimentArgs,
    StageClock,
    _arm,
    _enable_compile_cache,
    _finished,
    _machine,
    _train_once,
    evaluate_kept,
    kept_evaluation,
)
from benchmarks.tasks.seeds import TEST_SEEDS, VALIDATION_SEEDS
from graft_jax.backbone import load_backbone
from graft_jax.config import config_to_dict
from graft_jax.modes import Mode
from hosts import GraftOverrides

REFERENCE = "graft"


@dataclasses.dataclass(frozen=True)
class Arm:
    """One ablation: graft switches (`graft`), host fields (`host`) or other TrainConfig fields (`train`)
    changed over the reference graft, or an evaluation of another arm's weights (`of`) in another mode or
    with another sampler step count."""

    doc: str
    graft: dict = dataclasses.field(default_factory=dict)  # hosts.GraftOverrides fields replaced
    train: dict = dataclasses.field(default_factory=dict)  # other TrainConfig fields replaced (seed, ...)
    host: dict = dataclasses.field(default_factory=dict)  # HostOverrides fields replaced (grafted, oracle)
    of: str | None = None  # evaluate this arm's weights instead of training (None: trains)
    mode: Mode = "graft"  # graft_jax.modes
    num_steps: int | None = None  # sampler steps at evaluation (None: the sweep's)
    recipe: str = "mini_graft"  # benchmarks.run.experiment recipe: "mini_base_fair" is the fair base
    steps: int | None = None  # training steps (None: the sweep's), the schedule stretched to them

    @property
    def trains(self) -> bool:
        return self.of is None


RANDOM_BACKBONE = "random:benchmarks/assets/minirecon_cpu"
ARMS: dict[str, Arm] = {
    REFERENCE: Arm("the full graft (the reference arm)"),
    "bank_off": Arm("the reference graft evaluated with zero banks", of=REFERENCE, mode="bank_off"),
    "bank_shuffle": Arm("the reference graft evaluated with another episode's banks", of=REFERENCE,
                        mode="bank_shuffle"),
    "all_blocks": Arm("injection into every block instead of the last third", host={"grafted": "all"}),
    "no_dropout": Arm("no whole-graft dropout (p_drop = 0)", graft={"p_drop": 0.0}),
    "no_warmup": Arm("no graft-only warmup: the host adapts from the first update",
                     graft={"warmup_steps": 0}),
    "lora": Arm("LoRA host fine-tuning (rank 8) instead of full fine-tuning",
                train={"finetune": "lora", "lora_rank": 8}),
    "backbone_conv": Arm("the MiniRecon conv variant as the frozen backbone",
                         train={"backbone": "benchmarks/assets/minirecon_cpu_conv"}),
    "backbone_random": Arm("the MiniRecon ViT frozen at random init: geometry without learned features",
                           train={"backbone": RANDOM_BACKBONE}),
    "depth_predicted": Arm("the backbone's predicted metric depth instead of the measured one",
                           graft={"depth_source": "predicted"}),
    "logits_sqrt": Arm("attention logits gain x q.k / sqrt(head_dim) instead of gain x cosine",
                       graft={"logit_scale": "sqrt_head_dim"}),
    "sampler_5": Arm("the reference graft sampled with 5 Euler steps", of=REFERENCE, num_steps=5),
    "sampler_30": Arm("the reference graft sampled with 30 Euler steps (the paper's)", of=REFERENCE,
                      num_steps=30),
    "world_only": Arm("no end-effector-relative coordinates (world frame only)",
                      graft={"coordinates": "world"}),
    "camera_only": Arm("camera-frame coordinates only, as SpatialVLA", graft={"coordinates": "camera"}),
    "no_fourier": Arm("raw coordinates, no Fourier features (B = 0)", graft={"fourier_bands": 0}),
    "appearance_only": Arm("appearance only: the taps without geometry", graft={"coordinates": "none"}),
    "fair_base": Arm("the base continued for the same steps on the same data (no graft)",
                     recipe="mini_base_fair", mode="base"),
    # Last, so the shards of the arms above keep their arms. Every arm is one trained run, so its difference
    # from the reference holds a retrain's noise as well as its switch: this arm measures that noise alone.
    "graft_seed1": Arm("the reference recipe retrained with training seed 1 (what a retrain alone moves)",
                       train={"seed": 1}),
    # The oracles (issue 38): where the graft's signal is lost. Privileged target positions from the sim
    # state (Task.oracle_target) reach the policy in training and evaluation alike.
    "oracle_attention": Arm("the graft with its primary attention replaced by the target's 3x3 cells "
                            "(perfect selection: its upper bound)", host={"oracle": "attention"}),
    # As sharp as the taught attention (attention_loss_w01: 0.12 of the mass on the 3x3 cells) and never
    # wrong: 0.1 on the target's cells plus the uniform share (3x3 mass 0.1 + 0.9 x 9/432 = 0.119)
    "oracle_attention_soft": Arm("oracle_attention with 0.1 of the mass on the target's cells, the rest "
                                 "uniform (a taught attention's sharpness, never wrong)",
                                 host={"oracle": "attention", "oracle_mass": 0.1}),
    "oracle_token": Arm("no graft; the true target - end-effector offsets as one extra observation token "
                        "(what the geometry could buy)", recipe="mini_base_fair", mode="base",
                        host={"oracle": "token"}),
    # Candidates that make selection learnable (issue 38, step 2), one switch each, then together. At the
    # paper's gain 3 (clamp 8) even a perfect cosine margin puts 4.5% of the mass on one of 432 cells.
    "log_gain": Arm("the logit gain in log space, g = exp(s), from 10, clamped at 100 (Swin-v2's)",
                    graft={"logit_gain_param": "log", "logit_gain_init": 10.0, "logit_gain_max": 100.0}),
    "center_keys": Arm("only the keys read centred bank tokens: uniform attention is a mean-pooled path",
                       graft={"center": "keys"}),
    "graft_lr10": Arm("the graft's learning rate 10x the host's", graft={"lr_scale": 10.0}),
    "selection": Arm("log gain from 10 (clamp 100), keys-only centring and the graft's 10x learning rate",
                     graft=SELECTION),
    # Selection taught (issue 38, step 2): the demonstrations' privileged target pulls the primary attention
    # onto its 3x3 cells in training (-log of their mass, every grafted block); the policy acts without it.
    # At uniform attention the term is log(432 / 9) = 3.87, so 0.01 gives it about twice the flow loss.
    "attention_loss": Arm("an auxiliary loss, weight 0.01, pulls the primary attention onto the target's "
                          "3x3 cells in training (no target at test time)",
                          graft={"attention_loss": 0.01}),
    # Is it the suite or the budget? The fair base and the oracle token trained 5x longer on the same frames.
    "fair_base_1500": Arm("the fair base trained for 1500 steps (5x) on the same frames",
                          recipe="mini_base_fair", mode="base", steps=1500),
    "oracle_token_1500": Arm("the oracle token trained for 1500 steps (5x) on the same frames",
                             recipe="mini_base_fair", mode="base", host={"oracle": "token"}, steps=1500),
    # The leading candidate retrained with training seed 1, beside graft_seed1: whether its lead over the
    # reference is larger than what a retrain alone moves.
    "fair_base_seed1": Arm("the fair base retrained with training seed 1", recipe="mini_base_fair",
                           mode="base", train={"seed": 1}),
    "selection_seed1": Arm("the selection candidate retrained with training seed 1",
                           graft=SELECTION, train={"seed": 1}),
    "attention_loss_w01": Arm("the attention_loss candidate at weight 0.1 (10x): does more selection buy "
                              "more?",
                              graft={"attention_loss": 0.1}),
    "attention_loss_w01_seed1": Arm("the attention_loss candidate at weight 0.1, training seed 1",
                                    graft={"attention_loss": 0.1}, train={"seed": 1}),
    "attention_loss_seed1": Arm("the attention_loss candidate retrained with training seed 1",
                                graft={"attention_loss": 0.01}, train={"seed": 1}),
    # Fewer, coarser cells (issue 38, step 2): the same 18x24 taps mean-pooled 2x2 onto a 9x12 bank, so
    # attention picks among 108 cells, not 432 (the target's 3x3 cells are 1/12 of the mass when uniform)
    "pooled_bank": Arm("a 2x2-pooled bank: the 18x24 taps mean-pooled onto 9x12 = 108 cells per view",
                       graft={"tap_pool": 2}),
    # The two together: on 108 coarser cells the target's 3x3 cells cover 4x the table, so taught attention
    # may land on it, at a quarter of the cost (what it found: benchmarks/results/ablate_validation/README.md)
    "pooled_attention_loss": Arm("the pooled bank with the attention loss at weight 0.1",
                                 graft={"tap_pool": 2, "attention_loss": 0.1}),
    # Taught and sharpened: pooled_attention_loss reached 4.5x uniform where the oracle's mask is 12x on
    # 9x12; the log gain (from 10, clamp 100) lets the softmax concentrate that far
    "pooled_selection_attention_loss": Arm("pooled_attention_loss with the selection arm's log gain, "
                                           "keys-only centring and 10x graft learning rate",
                                           graft={**SELECTION, "tap_pool": 2,
                                                  "attention_loss": 0.1}),
    # Where the taught pooled selection (0.8 of the mass, the target first on 90 %) falls short of the
    # oracle: perfect selection on the same pooled bank, and the taught sharp selection on the paper's grid
    "pooled_oracle_attention": Arm("oracle_attention on the 2x2-pooled bank (9x12 cells)",
                                   host={"oracle": "attention"}, graft={"tap_pool": 2}),
    "selection_attention_loss": Arm("the attention loss at weight 0.1 with the selection arm's log gain, "
                                    "keys-only centring and 10x graft learning rate (18x24)",
                                    graft={**SELECTION, "attention_loss": 0.1}),
    # Selection first (issue 38, step 2: a warmup long enough to matter): the taught graft alone for 200 of
    # the 300 steps, so the host's fine-tuning starts from a graft that already looks at the target
    "selection_attention_loss_warmup200": Arm("selection_attention_loss with 200 graft-only warmup steps "
                                              "(of 300; the reference: 50)",
                                              graft={**SELECTION, "attention_loss": 0.1,
                                                     "warmup_steps": 200}),
    # A geometric prior on selection (issue 38, step 2): each head's logits fall off as -||p_j - q||^2 /
    # 2 sigma^2 from a query point the action token moves (at the hand at init, sigma 0.1 m, learned). In
    # benchmarks.analysis.bank_readout (../results/bank_readout/README.md) the bias at the paper's gain 3
    # locks onto the hands' cells, while with the log gain from 10 it gives the best readout (R^2 0.65)
    "geometric_bias": Arm("a geometric logit bias: -||p_j - q_h||^2 / 2 sigma_h^2 from a learned per-head "
                          "query point about the hand (sigma learned, from 0.1 m)",
                          graft={"geometric_bias": True}),
    "selection_geometric_bias": Arm("the selection arm with the geometric logit bias",
                                    graft={**SELECTION, "geometric_bias": True}),
}
SELECTION_ARMS = ("log_gain", "center_keys", "graft_lr10", "selection", "attention_loss", "pooled_bank")
# The sweep `make ablate` runs (the paper's ablations and ours); the oracle, selection and retrain arms of
# issue 38 are for the validation preset, where recipe choices are made.
PAPER_ARMS = tuple(ARMS)[:tuple(ARMS).index("graft_seed1") + 1]
# The oracle reading (issue 38, step 1): the arms that decide where the signal is lost.
ORACLE_ARMS = ("oracle_attention", "oracle_token", "fair_base")
# The readings of the report: each group's arms against the reference (what removing it costs).
GEOMETRY_ARMS = ("appearance_only", "world_only", "camera_only", "no_fourier")
FEATURE_ARMS = ("backbone_random", "backbone_conv")
RETRAIN_ARMS = ("graft_seed1",)


@dataclasses.dataclass(frozen=True)
class AblateArgs:
    run: str = "ablate_cpu"  # results: benchmarks/results/<run>/, checkpoints: runs/<run>/<arm>
    # base, data, steps, batch, learning rate, seeds and sampler of every arm (benchmarks.run.experiment's)
    experiment: ExperimentArgs = ExperimentArgs(
        data=dataclasses.replace(T.SUITE_DATA, tasks=DEMO_TASKS), steps=300,
        graft=GraftOverrides(warmup_steps=50),
        seeds=f"{TEST_SEEDS.split(':')[0]}:30", diagnostics_seeds=None,
    )
    arms: tuple[str, ...] = PAPER_ARMS
    shard: str | None = None  # "I/N": this process takes every N-th arm from the I-th (independent jobs)
    # train and evaluate nothing: write the report from the evaluations kept so far (titled partial while
    # arms are missing), to read where a sweep that spans sessions stands
    report_partial: bool = False

    def __post_init__(self):
        unknown = [a for a in self.arms if a not in ARMS]
        if unknown or not self.arms:
            raise ValueError(f"arms: expected names from {sorted(ARMS)}, got {list(self.arms)}")
        if REFERENCE not in self.arms:
            raise ValueError(f"arms: the reference arm {REFERENCE!r} is what every arm is compared with; "
                             f"got {list(self.arms)}")
        missing = sorted({ARMS[a].of for a in self.arms if ARMS[a].of} - set(self.arms))
        if missing:
            raise ValueError(f"arms: evaluation-only arms need the arm they evaluate: add {missing}")
        if self.shard is not None:
            parts = self.shard.split("/")
            ok = len(parts) == 2 and all(p.isdigit() for p in parts) and int(parts[0]) < int(parts[1])
            if not ok:
                raise ValueError(f"shard: expected 'I/N' with 0 <= I < N, got {self.shard!r}")


PRESETS = {
    "cpu": ("2-core CPU (<= 4 h, resumable): 3 tasks x 2 configs x 30 test seeds, 300 steps an arm.",
            AblateArgs()),
    "gpu": ("one GPU: the whole suite x 2 configs x 100 test seeds, 3000 steps x batch 128 an arm.",
            AblateArgs(run="ablate_gpu", experiment=dataclasses.replace(
                ExperimentArgs(), steps=3000, graft=GraftOverrides(warmup_steps=300), batch_size=128,
                microbatches=1, diagnostics_seeds=None))),
    "validation": ("the CPU sweep on the validation seeds, every arm (issue 38's too): where recipe choices "
                   "are made.",
                   AblateArgs(run="ablate_validation", arms=tuple(ARMS), experiment=dataclasses.replace(
                       AblateArgs().experiment, seeds=f"{VALIDATION_SEEDS.split(':')[0]}:30"))),
}


def arm_config(a: AblateArgs, name: str, runs: str) -> T.TrainConfig:
    """The TrainConfig of a trained arm: experiment's recipe on the base's host with the arm's switch."""
    arm, x = ARMS[name], a.experiment
    if arm.recipe == "mini_base_fair":
        cfg = _arm(x, arm.recipe, name, runs)
    else:
        cfg = _arm(x, arm.recipe, "graft", runs, graft=x.graft, backbone=x.backbone, finetune=x.finetune)
    cfg = dataclasses.replace(cfg, exp_name=name, **arm.train,
                              graft=dataclasses.replace(cfg.graft, **arm.graft))
    return _longer(_with_host(cfg, arm.host), arm.steps)


def _longer(cfg: T.TrainConfig, steps: int | None) -> T.TrainConfig:
    """cfg trained for `steps` (None: as it is) on the same frames: its decay and saves stretched to them."""
    if steps is None:
        return cfg
    return dataclasses.replace(cfg, steps=steps, save_interval=max(steps // 4, 1),
                               optimizer=dataclasses.replace(cfg.optimizer, decay_steps=steps))


def _with_host(cfg: T.TrainConfig, fields: dict) -> T.TrainConfig:
    """cfg with the arm's HostOverrides fields replaced (none: cfg itself)."""
    if not fields:
        return cfg
    return dataclasses.replace(cfg, host_overrides=dataclasses.replace(cfg.host_overrides, **fields))


def my_arms(a: AblateArgs) -> list[str]:
    """The arms this process trains and evaluates (every arm without --shard)."""
    if a.shard is None:
        return list(a.arms)
    i, n = map(int, a.shard.split("/"))
    return list(a.arms)[i::n]


def run_sweep(a: AblateArgs, clock: StageClock | None = None, command: str | None = None) -> dict:
    """Train this process's arms (kept when finished), evaluate them (kept), report when all are in."""
    x = a.experiment
    if not os.path.isdir(os.path.join(x.base, "checkpoints")):
        raise FileNotFoundError(f"experiment.base: no trained base at {x.base!r} (benchmarks.run.base_asset)")
    if x.data.max_frames is None:  # every arm trains on the same steps x batch frames (experiment's rule)
        x = dataclasses.replace(x, data=dataclasses.replace(x.data, max_frames=x.steps * x.batch_size))
        a = dataclasses.replace(a, experiment=x)
    runs = os.path.join("runs", a.run)
    out_dir = os.path.join(ROOT, "benchmarks", "results", a.run)
    os.makedirs(out_dir, exist_ok=True)
    clock = clock or StageClock()
    _enable_compile_cache(os.path.join("runs", "jax_cache"))
    mine = my_arms(a)
    configs = {n: arm_config(a, n, runs) for n in a.arms if ARMS[n].trains}
    # each trained arm's recipe, as the eval files keep it (JSON: tuples are lists)
    recipes = {n: json.loads(json.dumps(config_to_dict(c))) for n, c in configs.items()}
    tasks = x.eval_tasks or x.data.tasks
    ev = {n: dict(seeds=x.seeds, num_steps=ARMS[n].num_steps or x.num_steps, n_exec=x.n_exec) for n in a.arms}

    def kept(name: str) -> dict | None:  # the arm's evaluation kept for its recipe, with or without weights
        return kept_evaluation(os.path.join(out_dir, f"eval_{name}.json"), tasks, x.data.configs, ev[name],
                               recipes[ARMS[name].of or name])

    # an arm is trained unless it is, or every evaluation of its weights is kept (a checkout without runs/)
    todo = [n for n in mine if n in configs and not _finished(configs[n])
            and not all(kept(e) for e in a.arms if (ARMS[e].of or e) == n)]
    if a.report_partial:
        mine, todo = [], []
    backbones: dict[str, Any] = {}

    def evaluate_arm(name: str) -> dict | None:
        """The arm's raw result: kept, or evaluated here if it is this process's and its weights are trained;
        None while neither (another shard's arm, or weights not trained yet)."""
        arm = ARMS[name]
        trained, recipe = configs[arm.of or name], recipes[arm.of or name]  # the weights evaluated
        path = os.path.join(out_dir, f"eval_{name}.json")
        if not _finished(trained):
            got = kept(name)  # evaluated in a checkout that held the weights: the file names them
            if got is None and name in mine:
                print(f"{name}: {trained.exp_name} is not trained yet (another shard's); evaluated later")
            return got
        if name not in mine and not os.path.exists(path):
            return None
        # another shard's kept file is read (a stale one is redone here)
        bb = _backbone(backbones, trained.backbone) if name in mine and arm.mode != "base" else None
        return evaluate_kept(path, trained.run_dir, arm.mode, tasks, x.data.configs, ev[name], clock,
                             f"eval_{name}", backbone=bb, recipe=recipe)

    if todo:
        os.makedirs(x.data.root, exist_ok=True)
        with clock.stage("collect"), open(os.path.join(x.data.root, ".collect.lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # shards started together: one collects, the others then reuse
            collect_suite(x.data.root, x.data.tasks, x.data.configs, x.episodes, x.collect_batch)
        with clock.stage("load_frames"):
            frames = T.load_frames(x.data, horizon=max(c.host_config().horizon for c in configs.values()))
        # per backbone and depth source: the frozen taps (and predicted depth) of every frame, computed once
        taps: dict[tuple[str, bool], Any] = {}
        for name in todo:
            cfg, kw = configs[name], {}
            if cfg.backbone and ARMS[name].recipe != "mini_base_fair":
                bb = _backbone(backbones, cfg.backbone)
                key = (cfg.backbone, cfg.graft.depth_source == "predicted")
                if key not in taps:
                    with clock.stage(f"taps_{name}"):
                        # memory-mapped, one cache per backbone under the sweep's runs: a resumed sweep (or
                        # another shard, in turn) reads them back
                        taps[key] = policy.precompute_taps(bb, frames["rgb"], with_depth=key[1],
                                                           cache=taps_cache_dir(runs, *key))
                kw = {"backbone": bb, **(dict(zip(("taps", "predicted_depth"), taps[key], strict=True))
                                         if key[1] else {"taps": taps[key]})}
            with clock.stage(f"train_{name}"):
                _train_once(cfg, frames, **kw)
            for e in mine:  # its evaluations now, so each finished arm's result is on disk as it lands
                if (ARMS[e].of or e) == name:
                    evaluate_arm(e)
        del frames, taps
    fetch = kept if a.report_partial else evaluate_arm
    raw = {n: r for n in a.arms if (r := fetch(n)) is not None}
    missing = [n for n in a.arms if n not in raw]
    if missing and not (a.report_partial and REFERENCE in raw):
        print(f"not yet evaluated: {missing} (other shards'); the last shard to finish writes the report")
        return {"raw": raw, "missing": missing}
    partial = f" (partial: {len(raw)} of {len(a.arms)} arms; not yet evaluated: {', '.join(missing)})"
    info = {
        "title": f"spatial-graft ablations ({a.run}){partial if missing else ''}",
        "command": command or "python -m benchmarks.run.ablate " + " ".join(sys.argv[1:]),
        "base": x.base, "steps": x.steps, "batch_size": x.batch_size, "seeds": x.seeds,
        "seed_ranges": (f"evaluated on {x.seeds}, the seed range of `make experiment`'s test seeds "
                        f"{TEST_SEEDS}; recipe choices are made on the validation range {VALIDATION_SEEDS}"),
        "machine": _machine(), "stages": clock.rows,
    }
    out = {"raw": raw, "paths": write_sweep(out_dir, raw, info), "summary": summarize(raw)}
    return out | ({"missing": missing} if missing else {})


def taps_cache_dir(runs: str, backbone: str, with_depth: bool) -> str:
    """runs/taps/<backbone>[_depth]: one directory per backbone spec and depth source. A spec's basename
    alone named "random:DIR" as DIR, so the random-init arm and the reference overwrote each other's taps
    (each then recomputed them: ~8 min a time on one core)."""
    name = os.path.basename(os.path.normpath(backbone.removeprefix("random:")))
    return os.path.join(runs, "taps", ("random_" if backbone.startswith("random:") else "") + name
                        + ("_depth" if with_depth else ""))


def _backbone(cache: dict, spec: str):
    if spec not in cache:
        cache[spec] = load_backbone(spec)
    return cache[spec]


def summarize(raw: dict[str, dict], reference: str = REFERENCE) -> dict[str, Any]:
    """Per arm: report.summarize per config, and its difference from the reference arm with the pooled SE
    (report.pooled_diff_se), and paired over the same seeds (report.paired_difference): the goal error (cm)
    and the success (points; pairing removes how hard each scene is, which the pooled SE carries)."""
    out: dict[str, Any] = {}
    ref = raw[reference]
    for name, by_cfg in raw.items():
        row: dict[str, Any] = {}
        for c in report.CONFIGS:
            if c not in by_cfg:
                continue
            s, r = report.summarize(by_cfg[c]["per_task"]), report.summarize(ref[c]["per_task"])
            cell = {"avg": s["avg"], "avg_se": s["avg_se"], "diff": s["avg"] - r["avg"],
                    "pooled_se": report.pooled_diff_se(s, r)}
            for key, metric, closer, scale in (("goal_error_cm", "goal_error_paired", "arm_closer", 1.0),
                                               ("success", "success_paired", "arm_lost", 100.0)):
                e = report.episode_values(by_cfg[c]["per_task"], key)
                e_ref = report.episode_values(ref[c]["per_task"], key)
                comparable = e is not None and e_ref is not None and e.keys() == e_ref.keys() and len(e) > 1
                if name != reference and comparable:  # success in points; arm_lost: it fails, ref succeeds
                    cell[metric] = report.paired_difference({k: scale * v for k, v in e.items()},
                                                            {k: scale * v for k, v in e_ref.items()}, closer)
            row[c] = cell
        if all(c in row for c in report.CONFIGS):
            row["gap"] = row["clean"]["avg"] - row["randomized"]["avg"]
        out[name] = row
    return out


def table_markdown(summary: dict) -> str:
    lines = ["| arm | what changes | Clean SR | Randomized SR | Clean - graft | Randomized - graft | "
             "Clean-Rand gap | Clean SR vs graft, paired | Randomized SR vs graft, paired | "
             "Clean cm vs graft, paired | Randomized cm vs graft, paired |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, row in summary.items():
        cells = [f"{row[c]['avg']:.1f} ± {row[c]['avg_se']:.1f}" for c in report.CONFIGS]
        diffs = ["" if name == REFERENCE else f"{row[c]['diff']:+.1f} ± {row[c]['pooled_se']:.1f}"
                 for c in report.CONFIGS]
        sr = [_paired(row[c].get("success_paired"), 1) for c in report.CONFIGS]
        cm = [_paired(row[c].get("goal_error_paired")) for c in report.CONFIGS]
        gap = f"{row['gap']:+.1f}" if "gap" in row else ""
        lines.append(f"| {name} | {ARMS[name].doc} | " + " | ".join(cells + diffs + [gap] + sr + cm) + " |")
    return "\n".join(lines)


def _paired(p: dict | None, digits: int = 2) -> str:
    return "" if p is None else f"{p['mean']:+.{digits}f} ± {p['se']:.{digits}f}"


def _z(p: dict) -> float:
    """mean / SE of a paired difference; SE 0 (every pair differs by the same amount, 0 when the arms act
    alike): +-inf, or 0 for no difference."""
    if p["se"] > 0:
        return p["mean"] / p["se"]
    return math.copysign(math.inf, p["mean"]) if p["mean"] else 0.0


PAIRED_METRICS = {"success_paired": "success", "goal_error_paired": "cm"}


def family(summary: dict, alpha: float = 0.05) -> list[dict[str, Any]]:
    """Every paired test of the report (arm x config x {success, cm} against the reference), with its z,
    two-sided normal p and Holm-adjusted p over the whole family: with ~17 arms, 2 configs and 2 metrics,
    about 3 of ~70 tests reach |z| >= 2 by chance alone, so one such arm is not yet a finding."""
    rows = [{"arm": n, "config": c, "metric": m, "z": _z(summary[n][c][m])}
            for n in summary if n != REFERENCE for c in report.CONFIGS for m in PAIRED_METRICS
            if m in summary[n].get(c, {})]
    for r in rows:
        r["p"] = report.z_two_sided_p(r["z"])
    for r, adjusted in zip(rows, report.holm([r["p"] for r in rows]), strict=True):
        r["p_holm"], r["separated_holm"] = adjusted, adjusted < alpha
    return rows


def family_line(rows: list[dict[str, Any]], alpha: float = 0.05) -> str:
    if not rows:
        return ""
    nominal = [r for r in rows if abs(r["z"]) >= 2]
    held = [f"{r['arm']} {r['config']} {PAIRED_METRICS[r['metric']]} ({r['z']:+.1f} SE, Holm p "
            f"{r['p_holm']:.3f})" for r in rows if r["separated_holm"]]
    chance = len(rows) * report.z_two_sided_p(2.0)
    return (f"**The family of {len(rows)} paired tests** (each arm × config × {{success, cm}} against the "
            f"full graft): {len(nominal)} reach |z| ≥ 2, where about {chance:.1f} would by chance alone; "
            f"after Holm's correction at a family-wise {alpha:.0%}, "
            + ("separated: " + "; ".join(held) if held else "none is separated") + ".")


def _against(cell: dict) -> tuple[float, float, str]:
    """(paired success z, paired cm z, verdict) of an arm against its reference: "beats" when its paired
    success is >= 2 SE above or its paired goal error >= 2 SE below (it ends closer), "below" when it is
    >= 2 SE the other way on either (and beats on neither), else "not separated"."""
    zs = _z(cell["success_paired"]) if "success_paired" in cell else 0.0
    zc = _z(cell["goal_error_paired"]) if "goal_error_paired" in cell else 0.0
    verdict = "beats" if zs >= 2 or zc <= -2 else "below" if zs <= -2 or zc >= 2 else "not separated"
    return zs, zc, verdict


ORACLE_VERDICTS = {  # (oracle_token beats, oracle_attention beats) -> where the signal is lost
    (False, False): "even the true target buys nothing here: this suite and budget do not reward geometry "
                    "(issue 38 step 3)",
    (True, False): "the geometry pays, but perfect selection does not carry it: the value path or the "
                   "injection scale loses the signal",
    (False, True): "perfect selection pays through the graft's own value path, where the raw offsets as a "
                   "new token do not (yet): learning to select is the bottleneck",
    (True, True): "both oracles pay: learning to select is the bottleneck",
}


def oracle_reading(raw: dict[str, dict]) -> str:
    """Issue 38's step 1: the oracles and the graft against the fair base, per config, and what that says
    (ORACLE_VERDICTS; a graft that beats the base already selects)."""
    if not all(n in raw for n in (*ORACLE_ARMS, REFERENCE)):
        return ""
    vs_base = summarize(raw, reference="fair_base")
    out = ["**The oracles against the fair base** (arm minus fair base; success points paired ± SE, goal "
           "error cm paired ± SE, negative cm: the arm ends closer; 'beats' or 'below' at >= 2 SE on "
           "either):"]
    for c in report.CONFIGS:
        got = {}
        for n in ("oracle_token", "oracle_attention", REFERENCE):
            cell = vs_base[n][c]
            zs, zc, got[n] = _against(cell)
            label = {"beats": "beats the fair base", "below": "below the fair base"}.get(got[n], got[n])
            out.append(f"- {c}, {n}: {cell['diff']:+.1f} points ({_paired(cell.get('success_paired'), 1)} "
                       f"paired, {zs:+.1f} SE), {_paired(cell.get('goal_error_paired'))} cm ({zc:+.1f} SE): "
                       + label)
        verdict = ("the graft itself beats the fair base" if got[REFERENCE] == "beats" else
                   ORACLE_VERDICTS[(got["oracle_token"] == "beats", got["oracle_attention"] == "beats")])
        out.append(f"- **{c}: {verdict}.**")
    return "\n".join(out)


def reading(summary: dict) -> str:
    """What the geometry buys against what the features buy, in numbers: the reference minus each group's
    arms, separated when the difference is at least 2 pooled SE (success) or 2 SE (paired cm)."""
    out = []
    for title, group in (("What the geometry buys", GEOMETRY_ARMS), ("What the features buy", FEATURE_ARMS),
                         ("What a retrain alone moves", RETRAIN_ARMS)):
        rows = [n for n in group if n in summary]
        if not rows:
            continue
        out.append(f"**{title}** (graft minus the arm; success points ± pooled SE, cm ± paired SE, positive "
                   "cm: the arm ends farther from the goal):")
        for n in rows:
            parts = []
            for c in report.CONFIGS:
                cell = summary[n][c]
                d, se = -cell["diff"], cell["pooled_se"]
                sep = "separated" if se > 0 and abs(d) >= 2 * se else "not separated"
                text = f"{c} {d:+.1f} ± {se:.1f} ({sep})"
                p = cell.get("success_paired")
                if p is not None:
                    text += f", paired {-p['mean']:+.1f} ± {p['se']:.1f} ({-_z(p):+.1f} SE)"
                p = cell.get("goal_error_paired")
                if p is not None:
                    text += f", {p['mean']:+.2f} ± {p['se']:.2f} cm ({_z(p):+.1f} SE)"
                parts.append(text)
            out.append(f"- {n} ({ARMS[n].doc}): " + "; ".join(parts))
        out.append("")
    out.append(family_line(family(summary)))
    return "\n".join(out).strip()


def bar_chart(summary: dict, path: str, title: str = "") -> str:
    """Fig. ablations (b): each arm's success minus the reference's, with pooled-SE error bars, Clean
    (green) and Randomized (terracotta) bars overlapping at each arm; beside it the paired goal-error
    difference (cm), which resolves arms whose success rates sit near 0."""
    import matplotlib  # lazy: optional dependency

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: optional dependency

    arms = [n for n in summary if n != REFERENCE]
    colours = dict(zip(report.CONFIGS, report.CONFIG_COLOURS, strict=True))
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 0.32 * len(arms) + 1.4), dpi=150, sharey=True)
    y = np.arange(len(arms))
    for c, off in (("clean", -0.1), ("randomized", 0.1)):
        axes[0].barh(y + off, [summary[n][c]["diff"] for n in arms], height=0.5, color=colours[c], alpha=0.8,
                     xerr=[summary[n][c]["pooled_se"] for n in arms], capsize=2, label=c.capitalize(),
                     error_kw={"elinewidth": 0.8})
        paired = [summary[n][c].get("goal_error_paired") for n in arms]
        axes[1].barh(y + off, [p["mean"] if p else 0.0 for p in paired], height=0.5, color=colours[c],
                     alpha=0.8, xerr=[p["se"] if p else 0.0 for p in paired], capsize=2,
                     error_kw={"elinewidth": 0.8})
    axes[0].set_yticks(y, arms, fontsize=7)
    axes[0].invert_yaxis()
    axes[0].set_xlabel("SR minus the full graft's (points)", fontsize=7)
    axes[1].set_xlabel("cm from the goal minus the full graft's, paired", fontsize=7)
    for ax in axes:
        ax.axvline(0, color="k", lw=0.6)
        ax.tick_params(labelsize=7)
        ax.spines[["top", "right"]].set_visible(False)
    axes[0].legend(frameon=False, fontsize=7)
    if title:
        fig.suptitle(title, fontsize=8)
    return report.save_figure(fig, path)


def write_sweep(out_dir: str, raw: dict, info: dict) -> dict[str, str]:
    """results.json (raw, summary), ablations.png and report.md under out_dir."""
    summary = summarize(raw)
    paths = {k: os.path.join(out_dir, f) for k, f in
             (("results", "results.json"), ("report", "report.md"), ("figure", "ablations.png"))}
    extra = {"oracle_reading": oracle_reading(raw)} if all(n in raw for n in ORACLE_ARMS) else {}
    write_json(paths["results"], {"info": info, "raw": raw, "summary": summary, "family": family(summary),
                                  **extra})
    bar_chart(summary, paths["figure"], info.get("title", ""))
    md = [f"# {info['title']}", ""]
    md += [f"- {k}: {v}" for k, v in info.items() if k not in ("title", "stages")]
    md += ["", "## Each arm against the full graft", "",
           "Success rate (%), task average ± binomial SE; differences ± the pooled SE of the difference "
           "(report.pooled_diff_se); paired: the per-episode difference from the full graft on the same "
           "seeds, mean ± SE, of the success (points) and of the goal error (cm).", "",
           table_markdown(summary), "", "![ablations](ablations.png)",
           "", "## Reading", "", reading(summary), "", oracle_reading(raw), "", "## Stages (seconds)", "",
           report.stage_table(info["stages"]), ""]
    write_text(paths["report"], "\n".join(md))
    print(table_markdown(summary))
    print(f"report: {paths['report']}")
    return paths


def main() -> None:
    run_sweep(tyro.extras.overridable_config_cli(PRESETS))


if __name__ == "__main__":
    main()
