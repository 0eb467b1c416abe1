"""Train a host (pi0.5-like or DiT), ungrafted or grafted, on MJX demonstrations (openpi-style CLI).

    python -m benchmarks.run.train pi05_mini_base --exp-name demo_base
    python -m benchmarks.run.train pi05_mini_graft --exp-name demo_graft --init-from runs/demo_base
    python -m benchmarks.run.train pi05_mini_graft --exp-name demo_graft --resume   # continue the latest step

Presets (PRESETS below) are frozen TrainConfigs; tyro overrides any field: the host by name (`--host
dit_mini`, a hosts.PRESETS preset), its fields (`--host-overrides.horizon 8`) and the graft's switches
(`--graft.p-drop 0`, `--graft.tap-pool 2`: hosts.GraftOverrides), resolved in TrainConfig.host_config. The
paper's recipe: the host's own flow loss with the banks in its conditioning; the graft starts from the
trained base (`--init-from`), trains alone for `graft.warmup_steps`, then with the host (`finetune`: full,
lora, or graft_only, Fast-WAM's); openpi's AdamW + warmup/cosine + global-norm clipping. The frozen
backbone's taps (and predicted depth) are computed once per frame. Frame params and normalisation are fitted
on the training split (or inherited from init_from) and stored in every checkpoint with the optimizer
state, step, RNG, config and data position (= step).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import operator
import os
import shutil
import time
from collections.abc import Mapping
from typing import Any, ClassVar, Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from flax import nnx

import hosts
from benchmarks import policy
from benchmarks.data import loader as reader
from benchmarks.data.loader import BatchSampler
from benchmarks.sim import cpu_compiler_options
from graft_jax.backbone import load_backbone
from graft_jax.config import (
    config_to_dict,
    is_int,
    is_real,
    require,
    require_ints,
    require_literals,
)
from graft_jax.invariant import check_invariant
from graft_jax.train import (
    CheckpointManager,
    MetricsLog,
    OptimizerConfig,
    Progress,
    fsdp_sharding,
    init_train_state,
    make_mesh,
    make_optimizer,
    make_train_step,
    replicated,
    shard_batch,
)
from graft_jax.train.normalize import NormStats, fit_norm_stats
from hosts import PRESETS as HOST_PRESETS
from hosts import GraftOverrides, HostOverrides, augment_observation

AUGMENT_KEY = 0x41554721  # folded into a step's key for its augmentation draws


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Demonstrations written by `python -m benchmarks.data.collect` (see benchmarks/README.md)."""

    root: str = "data/demo"
    tasks: tuple[str, ...] = ("touch_top",)
    configs: tuple[str, ...] = ("clean", "randomized")
    max_frames: int | None = None  # subsample the training frames (CPU budget); None = all
    frame_stride: int = 1  # every frame_stride-th observation of an episode (benchmarks.data.loader)
    # True: openpi's delta actions (benchmarks.policy.DELTA_MASK), targets relative to the chunk's start
    # state. Off: this suite's targets are places in the world, and delta policies drift closed-loop
    # (benchmarks/results/stem_touch_top/README.md). A run from init_from takes its base's choice.
    delta_actions: bool = False
    # True: openpi's training-time image augmentation of the host's views (hosts.core.augment: crop,
    # rotation, colour jitter); the graft's banks read the unaugmented taps and depth.
    augment_images: bool = False
    # absent from configs written before they existed (the shipped base): absolute actions, no augmentation
    ADDED_FIELDS: ClassVar[tuple[str, ...]] = ("delta_actions", "augment_images")

    def __post_init__(self):
        require(isinstance(self.root, str) and self.root != "", "root", self.root, "a data directory path")
        for name in ("tasks", "configs"):
            v = getattr(self, name)
            require(isinstance(v, (tuple, list)) and len(v) > 0 and all(isinstance(x, str) and x for x in v),
                    name, v, "a non-empty tuple of names")
        require(self.max_frames is None or is_int(self.max_frames), "max_frames", self.max_frames,
                "None (all frames) or a positive int")
        require_ints(self, "frame_stride")
        require(isinstance(self.delta_actions, bool), "delta_actions", self.delta_actions, "a bool")
        require(isinstance(self.augment_images, bool), "augment_images", self.augment_images, "a bool")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    host: str = "pi05_mini"  # a hosts.PRESETS name (pi05_*, dit_*; stored by name); *_base is ungrafted
    # host fields replaced over the preset (--host-overrides.horizon 8); resolved by host_config()
    host_overrides: HostOverrides = HostOverrides()
    exp_name: str = ""  # the run directory is runs_dir/exp_name
    runs_dir: str = "runs"
    data: DataConfig = DataConfig()
    backbone: str | None = "benchmarks/assets/minirecon_cpu"  # MiniRecon dir (train_backbone); grafts only
    init_from: str | None = (
        None  # checkpoint dir whose "host" params start this run (graft: the trained base)
    )
    steps: int = 400
    # the graft's switches, each declared once in hosts.GraftOverrides (--graft.tap-pool 2,
    # --graft.warmup-steps 60, --graft.lr-scale 10); resolved into the host by host_config()
    graft: GraftOverrides = GraftOverrides()
    # after the graft's warmup: host + graft, LoRA adapters + graft, or the graft alone (host frozen:
    # Fast-WAM's recipe)
    finetune: Literal["full", "lora", "graft_only"] = "full"
    lora_rank: int = 8  # used when finetune == "lora"
    batch_size: int = 32
    # the batch's gradient averaged over this many sequential slices, one update (graft_jax.train
    # make_train_step): the CPU presets' 4 keeps a slice in cache (benchmarks/perf/train_step.py); a
    # conv-stem host wants 1 (conv_stem_in_loop)
    microbatches: int = 1
    optimizer: OptimizerConfig = OptimizerConfig(
        peak_lr=1e-3, warmup_steps=40, decay_steps=400, decay_lr=1e-4
    )
    dtype: Literal["float32", "bfloat16"] = "float32"
    fsdp_devices: int = 1
    seed: int = 0
    log_interval: int = 10
    save_interval: int = 200
    keep: int = 2
    resume: bool = False  # continue from the latest checkpoint of runs_dir/exp_name
    # save and stop once this much wall time has passed since train() was called, loading and compiling
    # included (--resume goes on)
    stop_after_s: float | None = None
    overwrite: bool = False  # delete runs_dir/exp_name first
    progress: bool = True
    # absent from configs written before it existed (the shipped base): those ran their preset as it is
    ADDED_FIELDS: ClassVar[tuple[str, ...]] = ("host_overrides", "microbatches")
    # the graft's switches were flat fields before GraftOverrides: a stored config of that layout reads in
    MOVED_FIELDS: ClassVar[dict[str, str]] = {
        "p_drop": "graft.p_drop", "graft_out_init_std": "graft.out_init_std",
        "graft_logit_scale": "graft.logit_scale", "graft_logit_gain_init": "graft.logit_gain_init",
        "graft_logit_gain_max": "graft.logit_gain_max", "graft_logit_gain_param": "graft.logit_gain_param",
        "graft_center": "graft.center", "graft_attention_loss": "graft.attention_loss",
        "graft_tap_pool": "graft.tap_pool", "bank_coordinates": "graft.coordinates",
        "bank_fourier_bands": "graft.fourier_bands", "bank_depth_source": "graft.depth_source",
        "graft_warmup_steps": "graft.warmup_steps", "graft_lr_scale": "graft.lr_scale",
    }

    def __post_init__(self):
        require(self.host in HOST_PRESETS, "host", self.host, f"a hosts preset: {sorted(HOST_PRESETS)}")
        require(isinstance(self.host_overrides, HostOverrides), "host_overrides", self.host_overrides,
                "a hosts HostOverrides")
        require(isinstance(self.data, DataConfig), "data", self.data, "a DataConfig")
        require(isinstance(self.optimizer, OptimizerConfig), "optimizer", self.optimizer,
                "an OptimizerConfig")
        require_ints(self, "steps", "batch_size", "fsdp_devices", "log_interval", "save_interval", "keep")
        require(is_int(self.microbatches) and self.batch_size % self.microbatches == 0, "microbatches",
                self.microbatches, f"a positive divisor of batch_size {self.batch_size}")
        require(isinstance(self.graft, GraftOverrides), "graft", self.graft, "a hosts GraftOverrides")
        # The warmup is the graft-only head of the run: at least one step must be left for the full stage.
        require(self.graft.warmup_steps < self.steps, "graft.warmup_steps", self.graft.warmup_steps,
                f"an int in [0, steps {self.steps})")
        if self.finetune == "lora":
            require_ints(self, "lora_rank")
        require(self.stop_after_s is None or (is_real(self.stop_after_s) and self.stop_after_s >= 0),
                "stop_after_s", self.stop_after_s, "None or seconds >= 0 (0: stop after the first step)")
        require_literals(self)
        self.host_config()  # the overrides fit the preset (HostConfig names the field that does not)

    @property
    def run_dir(self) -> str:
        return os.path.join(self.runs_dir, self.exp_name)

    def host_config(self, tap_channels: tuple[int, ...] | None = None) -> Any:
        """The run's host, resolved in this one place: the preset `host` with `host_overrides`, the
        graft's switches (`graft`) and the LoRA rank when finetune is "lora"; tap_channels: the widths of
        the backbone's taps (None: the preset's)."""
        return policy.host_config(self.host, overrides=self.host_overrides, graft=self.graft,
                                  lora_rank=self.lora_rank if self.finetune == "lora" else 0,
                                  tap_channels=tap_channels)


SUITE_TASKS = ("touch_top", "place_relative", "stack_on", "rank_by_size", "handover")
# 256 demonstrations per task and config (benchmarks.run.base_asset), every 4th frame: a from-scratch encoder
# lacks scenes more than steps (benchmarks/results/localization_probe_touch_top_clean.json)
SUITE_DATA = DataConfig(root="data/suite", tasks=SUITE_TASKS, frame_stride=4)
_MINI_OPT = OptimizerConfig(peak_lr=1e-3, warmup_steps=40, decay_steps=400, decay_lr=1e-4)
_SUITE_OPT = OptimizerConfig(peak_lr=1e-3, warmup_steps=200, decay_steps=4000, decay_lr=5e-5)
_GPU_OPT = OptimizerConfig(peak_lr=3e-4, warmup_steps=500, decay_steps=20_000, decay_lr=3e-5)
PRESETS: dict[str, tuple[str, TrainConfig]] = {
    "pi05_mini_base": (
        (
            "CPU demo base: pi05_mini host from scratch, 400 steps x batch 32 (measured on a loaded 2-core "
            "box: ~1.7 s/step at batch 8 after a ~3 min compile; a quiet-machine time is still to be "
            "measured)."
        ),
        TrainConfig(host="pi05_mini_base", steps=400, optimizer=_MINI_OPT, backbone=None, microbatches=4),
    ),
    "pi05_mini_suite_base": (
        (
            "The shipped base (benchmarks/assets/pi05_mini_base, python -m benchmarks.run.base_asset): "
            "pi05_mini from scratch on all 5 tasks, Clean and Randomized, 4k steps x batch 32 (2-core CPU, "
            "background)."
        ),
        TrainConfig(
            host="pi05_mini_base", data=SUITE_DATA, steps=4000, optimizer=_SUITE_OPT, backbone=None,
            save_interval=250, log_interval=25, microbatches=4,
        ),
    ),
    "pi05_mini_graft": (
        (
            "CPU demo graft: from the base (--init-from), 60 graft-only + 240 full steps, batch 32 (two step "
            "compiles: warmup and full)."
        ),
        TrainConfig(
            host="pi05_mini",
            steps=300,
            graft=GraftOverrides(warmup_steps=60),
            optimizer=dataclasses.replace(_MINI_OPT, decay_steps=300),
            microbatches=4,
        ),
    ),
    "pi05_mini_base_fair": (
        "CPU demo fair base: continues the base (--init-from) for the graft's 300 steps on the same data.",
        TrainConfig(
            host="pi05_mini_base",
            steps=300,
            backbone=None,
            optimizer=dataclasses.replace(_MINI_OPT, decay_steps=300),
            microbatches=4,
        ),
    ),
    "pi05_gpu_base": (
        (
            "GPU base: pi05_gpu host (width 512, 12 blocks) from scratch, bf16, 20k steps x batch 128 (one "
            "GPU; cost not measured yet)."
        ),
        TrainConfig(
            host="pi05_gpu_base",
            steps=20_000,
            batch_size=128,
            optimizer=_GPU_OPT,
            dtype="bfloat16",
            backbone=None,
            save_interval=2000,
            log_interval=100,
        ),
    ),
    "pi05_gpu_graft": (
        (
            "GPU graft: from the GPU base, 1k graft-only + 9k full steps, bf16, batch 128 (cost not measured "
            "yet)."
        ),
        TrainConfig(
            host="pi05_gpu",
            steps=10_000,
            graft=GraftOverrides(warmup_steps=1000),
            batch_size=128,
            dtype="bfloat16",
            optimizer=dataclasses.replace(_GPU_OPT, decay_steps=10_000),
            save_interval=2000,
            log_interval=100,
        ),
    ),
    "pi05_gpu_base_fair": (
        "GPU fair base: continues the GPU base for the graft's 10k steps on the same data.",
        TrainConfig(
            host="pi05_gpu_base",
            steps=10_000,
            batch_size=128,
            dtype="bfloat16",
            backbone=None,
            optimizer=dataclasses.replace(_GPU_OPT, decay_steps=10_000),
            save_interval=2000,
            log_interval=100,
        ),
    ),
}

# The DiT host (hosts.dit) through the same recipes: the host preset is the only switch. dit_mini_graft_only
# is the paper's Fast-WAM recipe: the graft alone trains, the host stays frozen for the whole run.
_DIT = {
    "dit_mini_base": ("CPU DiT base: dit_mini from scratch (the pi05_mini_base recipe).", "pi05_mini_base",
                      "dit_mini_base"),
    "dit_mini_graft": ("CPU DiT graft from the DiT base (the pi05_mini_graft recipe).", "pi05_mini_graft",
                       "dit_mini"),
    "dit_mini_base_fair": ("CPU DiT fair base: continues the DiT base for the graft's steps.",
                           "pi05_mini_base_fair", "dit_mini_base"),
}
# The recipes' 4 gradient slices speed up a patchify host's step, not a conv stem's (conv_stem_in_loop;
# benchmarks/results/train_step/README.md).
PRESETS.update({name: (doc, dataclasses.replace(PRESETS[recipe][1], host=host))
                for name, (doc, recipe, host) in _DIT.items()})
PRESETS["dit_mini_graft_only"] = (
    "CPU DiT graft, Fast-WAM's recipe: from the DiT base, only the graft trains (host frozen), 300 steps.",
    dataclasses.replace(PRESETS["pi05_mini_graft"][1], host="dit_mini", finetune="graft_only",
                        graft=GraftOverrides(warmup_steps=0)),
)


def conv_stem_in_loop(cfg: TrainConfig) -> bool:
    """Whether cfg's gradient slices would differentiate a conv stem inside the step's scan, which XLA:CPU
    runs several times slower than outside one (benchmarks/results/train_step/README.md); a frozen host
    (graft_only, or lora: the adapters are in the blocks) takes no stem gradient. benchmarks.run.experiment
    then uses 1 slice, and train() says so."""
    host_trains = cfg.finetune == "full"
    return cfg.microbatches > 1 and host_trains and bool(cfg.host_config().image.stem_strides)


def get_preset(name: str) -> TrainConfig:
    if name not in PRESETS:
        raise ValueError(f"preset: unknown {name!r}; known: {sorted(PRESETS)}")
    return PRESETS[name][1]


# batches built ahead of the step in worker threads (benchmarks.data.loader.prefetch): the same batches, off
# the step's critical path
PREFETCH_DEPTH = 3


def train(
    cfg: TrainConfig,
    frames: Mapping[str, np.ndarray] | None = None,
    *,
    backbone=None,
    taps: tuple[np.ndarray, ...] | None = None,
    predicted_depth: np.ndarray | None = None,
) -> dict[str, Any]:
    """Run cfg; returns {"run_dir", "step", "losses" (per logged step), "invariant", "finished"}.

    frames: in-memory training frames (benchmarks.policy.to_batch layout plus "actions"); None reads
    cfg.data from disk. backbone/taps: a loaded MiniRecon or its precomputed taps (grafted hosts);
    predicted_depth [n v gh gw]: the backbone's depth of every frame, beside taps, for graft.depth_source
    "predicted" (else computed here with the taps, in one encoder pass).
    """
    _prepare_run_dir(cfg)
    called = time.perf_counter()  # stop_after_s counts from here: a budget covers loading and compiling
    run = init_run(cfg, frames, backbone=backbone, taps=taps, predicted_depth=predicted_depth)
    cfg, grafted = run.cfg, run.host_cfg.graft is not None
    stages = _stages(cfg, grafted)
    groups = sorted({g for s in stages.values() for g in s})
    opts = {g: make_optimizer(_group_optimizer(cfg, g, grafted)) for g in groups}
    mesh = make_mesh(cfg.fsdp_devices)
    state = init_train_state(run.params, opts, cfg.seed)
    # fsdp_devices > 1 splits parameters and optimizer moments over "fsdp"; 1 replicates everything.
    shardings = fsdp_sharding(state, mesh)
    state = jax.device_put(state, shardings)
    ckpt = CheckpointManager(os.path.join(cfg.run_dir, "checkpoints"), max_to_keep=cfg.keep)
    if cfg.resume and ckpt.latest_step() is not None:
        state = _resume(ckpt, state, shardings, run.meta)
    steps = jit_steps(cfg, run.graphdef, opts, stages, shardings, mesh)
    log = MetricsLog(os.path.join(cfg.run_dir, "metrics.jsonl"))
    state, losses, stop = _loop(cfg, run, state, steps, ckpt, log, mesh, called)
    ckpt.close()
    out = {"run_dir": cfg.run_dir, "step": int(state.step), "losses": losses, "invariant": None,
           "finished": stop == cfg.steps}
    if grafted:
        out["invariant"] = _invariant(run.graphdef, state.params, run.host_cfg)
        log.write({"step": int(state.step), "invariant_passed": out["invariant"]["passed"],
                   "invariant_drift": out["invariant"]["drift"]})
    return out


@dataclasses.dataclass(frozen=True)
class Run:
    """What a run trains from, resolved before anything compiles (init_run)."""

    cfg: TrainConfig  # data.delta_actions as its base was trained
    host_cfg: Any  # resolved, the graft fitted to the taps it reads
    frames: Mapping[str, np.ndarray]  # the actions as the host learns them (delta or absolute)
    frozen: tuple[tuple[np.ndarray, ...] | None, np.ndarray | None]  # (taps, predicted depth) per frame
    norm: NormStats
    frame: Any  # graft_jax.geometry.FrameParams
    graphdef: Any
    params: dict[str, Any]  # {group: nnx.State} (benchmarks.policy.GROUPS)
    meta: dict[str, Any]  # what every checkpoint stores beside the arrays


def init_run(cfg: TrainConfig, frames=None, *, backbone=None, taps=None, predicted_depth=None) -> Run:
    """The frames and frozen taps, the norm stats and frame (the base's, else fitted), the fresh (or the
    base's) parameters and the checkpoint meta of cfg; refuses a graft without its base or inputs. The
    arguments are train()'s."""
    host_cfg = cfg.host_config()
    if frames is None:
        frames = _read_frames(cfg.data, host_cfg.horizon)
    host_cfg, taps, predicted_depth = _frozen_inputs(cfg, host_cfg, frames, backbone, taps, predicted_depth)
    cfg, frames, norm, frame = _norm_and_frame(cfg, host_cfg, frames)
    graphdef, params = _init_params(cfg, host_cfg, frame)
    grafted = host_cfg.graft is not None
    meta = {
        "config": config_to_dict(cfg),
        "host_config": config_to_dict(host_cfg),
        "frame": json.loads(frame.to_json()),
        "norm_stats": norm.to_json(),
        "data_position": 0,
        "grafted": grafted,
        "backbone": cfg.backbone if grafted else None,
    }
    return Run(cfg, host_cfg, frames, (taps, predicted_depth), norm, frame, graphdef, params, meta)


def jit_steps(cfg: TrainConfig, graphdef, opts: dict, stages: dict, shardings, mesh) -> dict[str, Any]:
    """One jitted train step per stage ("warmup": the graft alone; "main"), donating the state."""

    def loss(p, batch, key):
        if cfg.data.augment_images:  # its own key: the flow's noise draws are those of an unaugmented run
            obs, actions = batch
            batch = (augment_observation(jax.random.fold_in(key, AUGMENT_KEY), obs), actions)
        return hosts.loss_fn(policy.merge(graphdef, p), batch, key, train=True)

    if jax.default_backend() == "cpu" and conv_stem_in_loop(cfg):
        print(f"microbatches {cfg.microbatches} on a conv-stem host: on the CPU each step is ~7x slower than "
              "with --microbatches 1 (benchmarks.run.train.conv_stem_in_loop)")
    return {
        name: jax.jit(
            make_train_step(loss, opts, trainable, cfg.optimizer.clip_gradient_norm, cfg.microbatches),
            out_shardings=(shardings, replicated(mesh)),
            donate_argnums=0,
            compiler_options=cpu_compiler_options(),  # no YNNPACK fusions: faster (benchmarks.sim)
        )
        for name, trainable in stages.items()
    }


def _loop(cfg: TrainConfig, run: Run, state, steps: dict, ckpt, log, mesh, called: float):
    """Steps from state's to cfg.steps (or until stop_after_s): log, save; (state, losses, last step)."""
    sampler = BatchSampler(len(run.frames["state"]), cfg.batch_size, cfg.seed)
    start = int(state.step)
    bar = Progress(cfg.steps, start, desc=cfg.exp_name, disable=not cfg.progress)
    losses, t0, stop = {}, time.perf_counter(), cfg.steps
    batch_of = functools.partial(_device_batch, run, sampler, mesh)
    batches = reader.prefetch(batch_of, range(start, cfg.steps), PREFETCH_DEPTH)
    for i, batch in enumerate(batches, start):
        stage = "warmup" if "warmup" in steps and i < cfg.graft.warmup_steps else "main"
        state, m = steps[stage](state, batch)
        if (i + 1) % cfg.log_interval == 0 or i + 1 == cfg.steps or i == start:
            rec = {"step": i + 1, "stage": stage, **{k: float(v) for k, v in m.items()},
                   "steps_per_s": bar.update(i + 1, {"loss": m["loss"]}), "wall_s": time.perf_counter() - t0}
            losses[i + 1] = rec["loss"]
            log.write(rec)
        if i == start:
            print(f"first step (compiled) at {time.perf_counter() - called:.0f} s", flush=True)
        out_of_time = cfg.stop_after_s is not None and time.perf_counter() - called > cfg.stop_after_s
        if (i + 1) % cfg.save_interval == 0 or i + 1 == cfg.steps or out_of_time:
            ckpt.save(state, {**run.meta, "data_position": i + 1})
        if out_of_time:
            stop = i + 1
            print(f"stop_after_s={cfg.stop_after_s}: saved step {stop} of {cfg.steps}; --resume continues")
            break
    batches.close()  # stopped early: the workers are joined and the batches still queued dropped
    bar.close()
    return state, losses, stop


def load_frames(data: DataConfig, horizon: int) -> dict[str, np.ndarray]:
    """Every training frame of data.tasks x data.configs in memory, with its action chunk of `horizon`."""
    return reader.load_frames(
        data.root, tasks=data.tasks, configs=data.configs, horizon=horizon, max_frames=data.max_frames,
        frame_stride=data.frame_stride,
    )


def _prepare_run_dir(cfg: TrainConfig) -> None:
    """A named run dir, emptied by --overwrite; one with checkpoints needs --resume."""
    if not cfg.exp_name:
        raise ValueError("exp_name: expected a non-empty run name (--exp-name NAME)")
    if cfg.overwrite and not cfg.resume and os.path.exists(cfg.run_dir):
        shutil.rmtree(cfg.run_dir)
    with CheckpointManager(os.path.join(cfg.run_dir, "checkpoints")) as probe:  # closed before any refusal
        if probe.latest_step() is not None and not cfg.resume:
            raise ValueError(f"run dir {cfg.run_dir} already has checkpoints; pass --resume or --overwrite")


def _read_frames(data: DataConfig, horizon: int) -> dict[str, np.ndarray]:
    t0 = time.perf_counter()
    frames = load_frames(data, horizon)
    gb = sum(v.nbytes for v in frames.values()) / 1e9
    print(f"data: {len(frames['state'])} frames, {gb:.1f} GB, loaded in {time.perf_counter() - t0:.0f} s",
          flush=True)
    return frames


def _frozen_inputs(cfg: TrainConfig, host_cfg, frames, backbone, taps, predicted_depth):
    """(host_cfg fitted to the taps, taps, predicted depth): the frozen backbone's outputs of every frame,
    computed here unless given; the graft's inputs checked before anything compiles."""
    grafted = host_cfg.graft is not None
    # depth_source "predicted": the backbone's depth of every frame, computed once as its taps are
    predicted = grafted and host_cfg.graft.bank.depth_source == "predicted"
    if predicted_depth is not None and (not predicted or taps is None):
        raise ValueError("predicted_depth: expected only beside taps, for graft.depth_source 'predicted'")
    if grafted and (taps is None or (predicted and predicted_depth is None)):
        backbone = backbone if backbone is not None else _load_backbone(cfg)
        if predicted:  # one encoder pass gives both; taps given by the caller are kept
            own_taps, predicted_depth = policy.precompute_taps(backbone, frames["rgb"], with_depth=True)
            taps = own_taps if taps is None else taps
        else:
            taps = policy.precompute_taps(backbone, frames["rgb"])
    if taps is not None:  # the graft reads the taps it is given
        host_cfg = cfg.host_config(tap_channels=tuple(t.shape[-1] for t in taps))
    if grafted and host_cfg.graft.attention_loss > 0:
        if "target" not in frames:
            raise ValueError("graft.attention_loss: needs the frames' privileged target (shards collected "
                             "before it lack it: collect them again)")
        if getattr(host_cfg, "oracle", "none") == "attention":
            raise ValueError("graft.attention_loss: the oracle 'attention' host's attention is fixed; "
                             "expected 0 with it")
    if grafted and not cfg.init_from:
        raise ValueError(
            "init_from: a graft starts from the trained base checkpoint (the paper's recipe); "
            "pass --init-from RUN_DIR of the base"
        )
    return host_cfg, taps, predicted_depth


def _norm_and_frame(cfg: TrainConfig, host_cfg, frames):
    """(cfg, frames, norm, frame): the action space, normalisation and frame inherited from init_from (the
    host was trained with them), else fitted here on the training frames."""
    base_meta = None
    if cfg.init_from:
        with CheckpointManager(os.path.join(cfg.init_from, "checkpoints")) as base_ckpt:
            base_meta = base_ckpt.read_meta()
        base_delta = bool(base_meta["config"].get("data", {}).get("delta_actions", False))  # older: absolute
        if base_delta != cfg.data.delta_actions:
            print(f"data.delta_actions: {base_delta}, as the base {cfg.init_from} was trained")
            cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, delta_actions=base_delta))
    if cfg.data.delta_actions:
        frames = dict(frames, actions=policy.delta_actions(frames["actions"], frames["state"]))
    if base_meta is not None:
        norm = NormStats.from_json(base_meta["norm_stats"])
        frame = policy.frame_from_meta(base_meta, f"init_from {cfg.init_from}")
    else:
        norm = fit_norm_stats(frames["state"], frames["actions"])
        grid = (host_cfg.graft or HOST_PRESETS["pi05_mini"].graft).bank.grid_hw  # a base: the mini grid
        frame = policy.fit_frame_from(frames, grid)
    if host_cfg.graft is not None and host_cfg.graft.bank.coordinates == "camera":
        # camera-frame points get a centre and scale fitted on them, as world points do (the base's frame
        # is of world points): the ablation then differs in the frame alone, not in how finely it resolves
        cam = policy.fit_frame_from(frames, host_cfg.graft.bank.grid_hw, camera_frame=True)
        frame = frame.replace(centre=cam.centre, scale=cam.scale)
    return cfg, frames, norm, frame


def _init_params(cfg: TrainConfig, host_cfg, frame):
    """(graphdef, {group: state}) of a fresh host, its "host" group restored from init_from when given."""
    dtype = jnp.bfloat16 if cfg.dtype == "bfloat16" else jnp.float32
    graphdef, params = policy.init_params(host_cfg, frame, cfg.seed, dtype)
    if cfg.init_from:
        # the oracle token's projection is new over its base: it keeps its fresh init, the rest is restored
        fresh, kept = nnx.split_state(params["host"], nnx.PathContains("oracle_proj"), ...)
        with CheckpointManager(os.path.join(cfg.init_from, "checkpoints")) as base_ckpt:
            loaded, _ = base_ckpt.restore_groups(["host"], {"host": kept})
        params["host"] = nnx.merge_state(jax.tree.map(jnp.asarray, loaded["host"]), fresh)
    return graphdef, params


def _resume(ckpt: CheckpointManager, state, shardings, meta: dict):
    """state restored from the latest checkpoint (strict, verified) and placed as shardings say."""
    try:
        state, saved = ckpt.restore(state)
    except BaseException:
        ckpt.close()  # a refusal is the last thing printed: no orbax thread of this manager left running
        raise
    meta["data_position"] = saved["data_position"]
    return jax.device_put(state, shardings)


def _device_batch(run: Run, sampler: BatchSampler, mesh, i: int):
    """Step i's batch (the sampler's indices), on the devices."""
    idx = sampler.indices(i)
    raw = {k: v[idx] for k, v in run.frames.items() if k != "instruction"}
    if "instruction" in run.frames:
        raw["instruction"] = [run.frames["instruction"][j] for j in idx]
    frozen = jax.tree.map(operator.itemgetter(idx), run.frozen)  # None stays None
    return shard_batch(policy.to_batch(raw, run.host_cfg, run.norm, *frozen), mesh)


def _stages(cfg: TrainConfig, grafted: bool) -> dict[str, tuple[str, ...]]:
    if not grafted:
        return {"main": ("host",)}
    main = {"full": ("graft", "host"), "lora": ("graft", "lora"), "graft_only": ("graft",)}[cfg.finetune]
    stages = {"main": main}
    if cfg.graft.warmup_steps > 0 and main != ("graft",):  # graft_only: the whole run is the warmup's
        stages["warmup"] = ("graft",)
    return stages


def _group_steps(cfg: TrainConfig, group: str, grafted: bool) -> int:
    """Updates a group receives: the host/LoRA skip the warmup (their schedule starts after it)."""
    return cfg.steps if group == "graft" or not grafted else cfg.steps - cfg.graft.warmup_steps


def _group_optimizer(cfg: TrainConfig, group: str, grafted: bool) -> OptimizerConfig:
    """A group's schedule spans the steps it trains; the graft's rates are scaled by graft.lr_scale."""
    o, scale = cfg.optimizer, cfg.graft.lr_scale if group == "graft" else 1.0
    return dataclasses.replace(o, decay_steps=max(_group_steps(cfg, group, grafted), o.warmup_steps + 1),
                               peak_lr=o.peak_lr * scale, decay_lr=o.decay_lr * scale)


def _load_backbone(cfg: TrainConfig):
    if not cfg.backbone:
        raise ValueError("backbone: a grafted host needs a MiniRecon checkpoint dir (--backbone DIR)")
    return load_backbone(cfg.backbone)


def _invariant(graphdef, params, host_cfg) -> dict[str, Any]:
    """Proposition 1 on the final weights (strict: zero banks give Delta == 0 bitwise at every block)."""
    model = policy.merge(graphdef, params)
    rep = check_invariant(model.graft, host_cfg.graft, jax.random.PRNGKey(0))
    print(rep.table())
    return {"passed": bool(rep.passed), "drift": float(rep.drift), "criterion": rep.criterion,
            "dtype": rep.dtype}


def main() -> None:
    cfg = tyro.extras.overridable_config_cli({k: v for k, v in PRESETS.items()})
    out = train(cfg)
    print(json.dumps({k: v for k, v in out.items() if k != "losses"}, indent=1))


if __name__ == "__main__":
    main()
