"""Data-parallel and FSDP scaling of grafted-host training (issue 7): samples/s, step time, memory.

    python -m benchmarks.perf.scaling --preset pi05_gpu --devices 1,2,4,8 --strategy both --steps 200
    python -m benchmarks.perf.scaling --preset pi05_full --devices 1 --steps 100     # one H100/H200
    XLA_FLAGS=--xla_force_host_platform_device_count=2 \\
        python -m benchmarks.perf.scaling --preset pi05_mini --devices 1,2 --steps 5   # CPU code path

For every device count n (jax.devices()[:n]) and strategy ("dp": mesh (n, 1), parameters replicated;
"fsdp": mesh (1, n), parameters and optimizer moments split by graft_jax.train.fsdp_sharding) it builds
the host + graft of `--preset` with benchmarks.policy (as benchmarks.run.train does) and trains the graft
stage with full fine-tuning (groups "graft" + "host"; the frozen backbone is replaced by synthetic
precomputed taps, as train.py precomputes them) through graft_jax.train.make_train_step, on synthetic
batches: random RGB/depth/state/actions, pinhole K of the bank's image, random rigid T. Weak scaling:
the global batch is `--batch-per-device` x n (`--global-batch G`: strong scaling, G for every n).
Timed: `--warmup` steps (the first compiles), then `--steps` steps, each synchronised on its loss;
the few synthetic batches are placed on the mesh before timing (the data pipeline is not measured).
Recorded per run: samples/s, median step time, compile time, per-device peak memory
(device.memory_stats(), None on CPU; a process-lifetime peak, so later runs include earlier ones),
XLA's compiled memory analysis, efficiency = (samples/s / n) / samples/s(n = 1, dp), the loss curve,
and for n > 1 the max |loss_1 - loss_n| against a 1-device run of the same global batch
(`--check-steps` steps; identical batches and keys, so only reduction order differs).
JSON: benchmarks/results/scaling_<device-kind>_<preset>.json. NCCL NVLink multicast stays off
(NCCL_NVLS_ENABLE=0, TORCH_SYMM_MEM_DISABLE_MULTICAST=1, NVSHMEM_DISABLE_NVLS=1, set before jax loads).

pi05_full (3.47B params) on one 80 GB GPU: f32 params + grads + AdamW moments alone are ~56 GB, so
its parameters (and hence grads and moments, optax keeps them in the param dtype) are bfloat16:
~28 GB of state, batch 4 per device; the whole model (graft + trunk + expert + encoder) trains.
Cost: pi05_mini on 2 CPU cores ~2-4 min; pi05_gpu / pi05_full on one H100 ~1-3 min each, mostly
compile (estimates; the JSON records the measured times). Imports benchmarks, hosts, graft_jax.
"""

from __future__ import annotations

import os

for _k, _v in (
    ("NCCL_NVLS_ENABLE", "0"),
    ("TORCH_SYMM_MEM_DISABLE_MULTICAST", "1"),
    ("NVSHMEM_DISABLE_NVLS", "1"),
):
    os.environ.setdefault(_k, _v)  # before jax initialises its backends

import dataclasses  # noqa: E402
import datetime  # noqa: E402
import importlib.util  # noqa: E402
import platform  # noqa: E402
import re  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from typing import Any, Literal  # noqa: E402

import flax  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import jaxlib  # noqa: E402
import numpy as np  # noqa: E402
import tyro  # noqa: E402

import benchmarks.data.collect as collect  # noqa: E402
from benchmarks import policy  # noqa: E402
from benchmarks.data import fileio  # noqa: E402
from benchmarks.run import train as train_cli  # noqa: E402
from graft_jax.train import (  # noqa: E402
    fsdp_sharding,
    init_train_state,
    make_mesh,
    make_optimizer,
    make_train_step,
    replicated,
    shard_batch,
)
from graft_jax.train.normalize import fit_norm_stats  # noqa: E402
from hosts.pi05 import check_batch, loss_fn  # noqa: E402

ENV_VARS = ("NCCL_NVLS_ENABLE", "TORCH_SYMM_MEM_DISABLE_MULTICAST", "NVSHMEM_DISABLE_NVLS", "XLA_FLAGS")
TRAINABLE = ("graft", "host")  # benchmarks.run.train's main stage with finetune="full"
STRATEGIES = ("dp", "fsdp")
# Host preset -> (benchmarks.run.train preset whose optimizer and graft switches it uses, batch per device,
# FSDP min array size in MB: openpi's 4 for the GPU sizes; 0 on the CPU sizes, whose arrays are all < 4 MB).
PRESETS: dict[str, tuple[str, int, float]] = {
    "pi05_tiny": ("pi05_mini_graft", 1, 0.0),  # tests only
    "pi05_mini": ("pi05_mini_graft", 4, 0.0),
    "pi05_gpu": ("pi05_gpu_graft", 128, 4.0),  # the main job's GPU preset: its batch on one GPU
    "pi05_full": ("pi05_gpu_graft", 4, 4.0),  # bf16 params: see the module docstring
}


@dataclasses.dataclass(frozen=True)
class ScalingConfig:
    preset: str = "pi05_mini"
    devices: tuple[int, ...] = (1, 2, 4, 8)
    strategies: tuple[str, ...] = STRATEGIES
    steps: int = 20  # timed steps
    warmup: int = 2  # untimed steps first (the first one compiles)
    batch_per_device: int | None = None  # None: PRESETS (weak scaling: global batch = this x n)
    global_batch: int | None = None  # set: strong scaling, every n trains on this global batch
    dtype: str | None = None  # compute dtype; None: bfloat16 on GPU, float32 on CPU
    param_dtype: str | None = None  # None: bfloat16 for pi05_full, else float32
    fsdp_min_mbytes: float | None = None  # smaller arrays stay replicated under FSDP; None: PRESETS
    check_steps: int = 3  # loss-agreement steps against a 1-device run of the same global batch
    seed: int = 0
    collect: bool = False


def run_scaling(cfg: ScalingConfig) -> dict[str, Any]:
    """Every (strategy, n) run of cfg; returns the JSON record (without writing it)."""
    _check_config(cfg)
    setup = _Setup(cfg)
    avail = len(jax.devices())
    counts = [n for n in cfg.devices if n <= avail]
    record: dict[str, Any] = {
        "preset": cfg.preset, "config": dataclasses.asdict(cfg), "batch_per_device": setup.bpd,
        "fsdp_min_mbytes": setup.fsdp_min_mbytes, "dtype": setup.dtype_name,
        "param_dtype": setup.param_dtype_name, "trainable": list(TRAINABLE),
        "frozen": ["backbone (synthetic precomputed taps)"], "params": setup.param_counts,
        "optimizer": dataclasses.asdict(setup.opt_cfg), "skipped": [], "runs": [],
    }  # fmt: skip
    record["skipped"] += [f"n={n}: only {avail} devices visible" for n in cfg.devices if n > avail]
    refs: dict[int, list[float]] = {}
    for strategy in cfg.strategies:
        for n in counts:
            if strategy == "fsdp" and n == 1:
                record["skipped"].append("fsdp n=1: the same program as dp n=1 (mesh (1, 1))")
                continue
            g = cfg.global_batch or setup.bpd * n
            run = setup.run(jax.devices()[:n], strategy, g, cfg.warmup + cfg.steps, cfg.warmup)
            if n == 1 and strategy == "dp":
                refs.setdefault(g, run["losses"])  # same seed, batches and keys as any n-run of this batch
            if n > 1 and cfg.check_steps > 0:
                if g not in refs:
                    refs[g] = setup.run(jax.devices()[:1], "dp", g, cfg.check_steps, 0)["losses"]
                k = min(cfg.check_steps, len(run["losses"]))
                a, b = np.asarray(refs[g][:k]), np.asarray(run["losses"][:k])
                run["loss_check"] = {
                    "ref_global_batch": g, "steps": k, "losses_1": refs[g][:k],
                    "max_abs_diff": float(np.max(np.abs(a - b))),
                    "max_rel_diff": float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-30))),
                }  # fmt: skip
            record["runs"].append(run)
    base = next((r for r in record["runs"] if r["n"] == 1 and r["strategy"] == "dp"), None)
    for r in record["runs"]:
        r["efficiency"] = None if base is None else r["samples_per_s"] / r["n"] / base["samples_per_s"]
    record["collect"] = collect_scaling(counts) if cfg.collect else None
    return record


def collect_scaling(counts: list[int]) -> dict[str, Any]:
    """MJX demonstration collection sharded over devices, if benchmarks.data.collect exposes a batched
    rollout."""
    if importlib.util.find_spec("benchmarks.data.collect") is None:
        msg = (
            "skipped: benchmarks/data/collect.py does not exist yet; sharded collection needs a jit-able "
            "batched rollout there (keys [b] -> episodes with a success flag) to time over devices"
        )
        print(msg)
        return {"skipped": msg, "device_counts": counts}

    names = [n for n in dir(collect) if "rollout" in n.lower() and callable(getattr(collect, n))]
    msg = (
        "skipped: benchmarks.data.collect builds its jit(vmap) reset/chunk functions inside collect() and "
        f"exposes no batched rollout (module callables with 'rollout' in the name: {names}); sharding "
        "collection over devices needs e.g. make_rollout(args) -> (reset, run_chunk) taking a batch of keys"
    )
    print(msg)
    return {"skipped": msg, "device_counts": counts}


def synthetic_frames(host_cfg, n: int, seed: int) -> dict[str, np.ndarray]:
    """n random frames in benchmarks.policy.to_batch's raw layout (+ actions), with valid calibration."""
    rng = np.random.default_rng(seed)
    v, (h, w) = host_cfg.num_views, host_cfg.image_hw
    bh, bw = host_cfg.graft.bank.image_hw  # K is of the image the bank's grid cells sample
    K = np.array([[0.9 * bw, 0.0, (bw - 1) / 2], [0.0, 0.9 * bw, (bh - 1) / 2], [0.0, 0.0, 1.0]], np.float32)
    q, r = np.linalg.qr(rng.standard_normal((n, v, 3, 3)))
    R = q * np.sign(np.diagonal(r, axis1=-2, axis2=-1))[..., None, :]  # Haar-random orthonormal
    R[..., :, 2] *= np.sign(np.linalg.det(R))[..., None]  # det +1: rigid, not a reflection
    T = np.zeros((n, v, 4, 4), np.float32)
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, rng.uniform(-0.5, 0.5, (n, v, 3)), 1.0
    depth = rng.integers(200, 2000, (n, v, h, w)).astype(np.uint16)
    depth[rng.random((n, v, h, w)) < 0.02] = 0  # some invalid pixels (masked in the bank)
    return {
        "rgb": rng.integers(0, 256, (n, v, h, w, 3), dtype=np.uint8),
        "depth_mm": depth,
        "K": np.broadcast_to(K, (n, v, 3, 3)).copy(),
        "T_cam_to_world": T,
        "state": rng.uniform(-0.5, 0.5, (n, host_cfg.state_dim)).astype(np.float32),
        "instruction": ["put the red cube on the blue plate"] * n,
        "actions": rng.uniform(-0.5, 0.5, (n, host_cfg.horizon, host_cfg.action_dim)).astype(np.float32),
    }


def write_json(record: dict[str, Any], out: str | None = None) -> str:
    kind = re.sub(r"[^a-z0-9]+", "_", record["device"]["kind"].lower()).strip("_")
    path = out or os.path.join("benchmarks", "results", f"scaling_{kind}_{record['preset']}.json")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fileio.write_json(path, record)
    return path


def table(record: dict[str, Any]) -> str:
    rows = [
        f"{'strategy':8} {'n':>2} {'batch':>6} {'samples/s':>10} {'step ms':>9} {'eff':>6} "
        f"{'compile s':>9} {'peak GB':>8} {'max|dL|':>9}"
    ]
    for r in record["runs"]:
        peak = [m["peak_bytes_in_use"] for m in r["memory"] if m and m.get("peak_bytes_in_use")]
        dl = r.get("loss_check", {}).get("max_abs_diff")
        rows.append(
            f"{r['strategy']:8} {r['n']:>2} {r['global_batch']:>6} {r['samples_per_s']:>10.2f} "
            f"{1e3 * r['median_step_s']:>9.1f} {_fmt(r['efficiency'], '6.3f')} {r['compile_s']:>9.1f} "
            f"{_fmt(max(peak) / 2**30 if peak else None, '8.2f')} {_fmt(dl, '9.2e')}"
        )
    return "\n".join(rows)


class _Setup:
    """Host + graft params (initialised once), optimizers, the jit-able step and the batch pools."""

    def __init__(self, cfg: ScalingConfig):
        self.cfg = cfg
        train_preset, bpd, self.fsdp_min_mbytes = PRESETS[cfg.preset]
        if cfg.fsdp_min_mbytes is not None:
            self.fsdp_min_mbytes = cfg.fsdp_min_mbytes
        tcfg = train_cli.get_preset(train_preset)
        self.bpd = cfg.batch_per_device or bpd
        gpu = jax.devices()[0].platform == "gpu"
        self.dtype_name = cfg.dtype or ("bfloat16" if gpu else "float32")
        self.param_dtype_name = cfg.param_dtype or ("bfloat16" if cfg.preset == "pi05_full" else "float32")
        self.host_cfg = policy.host_config(cfg.preset, graft=tcfg.graft)
        self.opt_cfg = tcfg.optimizer
        fit = synthetic_frames(self.host_cfg, 32, cfg.seed)  # the "training split" of frame + norm fits
        self.norm = fit_norm_stats(fit["state"], fit["actions"])
        frame = policy.fit_frame_from(fit, self.host_cfg.graft.bank.grid_hw)
        self.graphdef, params = policy.init_params(self.host_cfg, frame, cfg.seed, jnp.dtype(self.dtype_name))
        pdt = jnp.dtype(self.param_dtype_name)
        for g in TRAINABLE:  # cast after init: policy.init_params initialises in float32
            params[g] = jax.tree.map(
                lambda x: x.astype(pdt) if jnp.issubdtype(x.dtype, jnp.floating) else x, params[g]
            )
        # Host copies: every run device_puts fresh buffers, so donating a run's state never deletes them.
        self.params = jax.device_get(params)
        self.param_counts = {g: int(sum(x.size for x in jax.tree.leaves(p))) for g, p in params.items()}
        self.opts = {g: make_optimizer(self.opt_cfg) for g in TRAINABLE}
        graphdef = self.graphdef

        def loss(p, batch, key):  # benchmarks.run.train's loss closure
            return loss_fn(policy.merge(graphdef, p), batch, key, train=True)

        self.step_fn = make_train_step(loss, self.opts, TRAINABLE, self.opt_cfg.clip_gradient_norm)
        self._pools: dict[int, list] = {}
        self._checked = False

    def batches(self, global_batch: int) -> list:
        """A few distinct global batches (cycled); batch i depends on (seed, global batch, i) only."""
        if global_batch not in self._pools:
            pool = []
            for i in range(min(4, self.cfg.warmup + self.cfg.steps)):
                raw = synthetic_frames(
                    self.host_cfg, global_batch, self.cfg.seed * 1_000_003 + global_batch * 101 + i
                )
                c = self.host_cfg.graft.bank
                taps = tuple(
                    np.random.default_rng([self.cfg.seed, global_batch, i, t])
                    .standard_normal((global_batch, self.host_cfg.num_views, c.tap_tokens, ch))
                    .astype(np.float16)
                    for t, ch in enumerate(c.tap_channels)
                )
                pool.append(policy.to_batch(raw, self.host_cfg, self.norm, taps))
            if not self._checked:  # refuse a malformed batch before jit (the host's own check)

                check_batch(self.host_cfg, pool[0], policy.merge(self.graphdef, self.params))
                self._checked = True
            self._pools[global_batch] = pool
        return self._pools[global_batch]

    def run(self, devices: list, strategy: str, global_batch: int, total: int, warmup: int) -> dict[str, Any]:
        n = len(devices)
        mesh = make_mesh(n if strategy == "fsdp" else 1, devices=devices)
        state = init_train_state(self.params, self.opts, self.cfg.seed)
        shardings = fsdp_sharding(state, mesh, self.fsdp_min_mbytes)  # all replicated when fsdp == 1
        state = jax.device_put(state, shardings)
        sharded = sum(
            x.nbytes
            for x, s in zip(jax.tree.leaves(state), jax.tree.leaves(shardings), strict=True)
            if not s.is_fully_replicated
        )
        total_bytes = sum(x.nbytes for x in jax.tree.leaves(state))
        # Batches placed on the mesh before timing: the step (compute + gradient collectives) is what
        # scales with n; the host data pipeline and its copies are benchmarks.run.train's, not measured here.
        pool = [shard_batch(b, mesh) for b in self.batches(global_batch)]
        jitted = jax.jit(self.step_fn, out_shardings=(shardings, replicated(mesh)), donate_argnums=0)
        t0 = time.perf_counter()
        compiled = jitted.lower(state, pool[0]).compile()
        compile_s = time.perf_counter() - t0
        losses, times = [], []
        for i in range(total):
            t0 = time.perf_counter()
            state, metrics = compiled(state, pool[i % len(pool)])
            losses.append(float(metrics["loss"]))  # synchronises the step
            times.append(time.perf_counter() - t0)
        timed = times[warmup:] or times
        out = {
            "strategy": strategy, "n": n, "global_batch": global_batch, "steps": len(timed), "warmup": warmup,
            "samples_per_s": global_batch * len(timed) / sum(timed), "median_step_s": float(np.median(timed)),
            "compile_s": compile_s, "state_bytes": int(total_bytes),
            "fsdp_sharded_fraction": sharded / total_bytes,
            "memory": [_memory(d) for d in devices], "compiled_memory": _compiled_memory(compiled),
            "losses": losses, "step_s": times,
        }  # fmt: skip
        del state
        print(
            f"  {strategy} n={n} batch={global_batch}: {out['samples_per_s']:.2f} samples/s, "
            f"median {1e3 * out['median_step_s']:.1f} ms, compile {compile_s:.1f} s, loss {losses[-1]:.5f}"
        )
        return out


@dataclasses.dataclass(frozen=True)
class ScalingArgs:
    preset: Literal[tuple(sorted(PRESETS))] = "pi05_mini"  # type: ignore[valid-type]
    devices: str = "1,2,4,8"
    """comma-separated device counts"""
    strategy: Literal["dp", "fsdp", "both"] = "both"
    steps: int = 20
    warmup: int = 2
    batch_per_device: int | None = None
    """weak scaling (default)"""
    global_batch: int | None = None
    """strong scaling: a fixed global batch"""
    dtype: Literal["float32", "bfloat16"] | None = None
    param_dtype: Literal["float32", "bfloat16"] | None = None
    fsdp_min_mbytes: float | None = None
    check_steps: int = 3
    seed: int = 0
    collect: bool = False
    out: str | None = None
    """JSON path (default benchmarks/results/scaling_<kind>_<preset>.json)"""


def main(argv: list[str] | None = None) -> dict[str, Any]:
    a = tyro.cli(ScalingArgs, args=argv, description=__doc__.split("\n")[0])
    cfg = ScalingConfig(
        preset=a.preset, devices=tuple(int(x) for x in a.devices.split(",") if x.strip()),
        strategies=STRATEGIES if a.strategy == "both" else (a.strategy,), steps=a.steps, warmup=a.warmup,
        batch_per_device=a.batch_per_device, global_batch=a.global_batch, dtype=a.dtype,
        param_dtype=a.param_dtype, fsdp_min_mbytes=a.fsdp_min_mbytes, check_steps=a.check_steps,
        seed=a.seed, collect=a.collect,
    )  # fmt: skip

    dev = jax.devices()[0]
    meta = {
        "command": "python -m benchmarks.perf.scaling " + " ".join(sys.argv[1:] if argv is None else argv),
        "device": {"kind": dev.device_kind, "platform": dev.platform, "count": len(jax.devices())},
        "versions": {"jax": jax.__version__, "jaxlib": _jaxlib_version(), "flax": flax.__version__,
                     "python": platform.python_version()},
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "env": {k: os.environ.get(k) for k in ENV_VARS},
    }
    print(f"scaling: {cfg.preset} on {len(jax.devices())} x {dev.device_kind}")
    record = {**meta, **run_scaling(cfg)}
    print(table(record))
    print("wrote", write_json(record, a.out))
    return record


def _check_config(cfg: ScalingConfig) -> None:
    if cfg.preset not in PRESETS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {cfg.preset!r}")
    if not cfg.devices or any(n < 1 for n in cfg.devices):
        raise ValueError(f"devices: expected positive device counts, got {cfg.devices}")
    bad = [s for s in cfg.strategies if s not in STRATEGIES]
    if bad or not cfg.strategies:
        raise ValueError(f"strategies: expected a non-empty subset of {STRATEGIES}, got {cfg.strategies}")
    if cfg.steps < 1 or cfg.warmup < 1 or cfg.check_steps < 0:
        raise ValueError(
            f"steps/warmup/check_steps: expected >= 1, >= 1, >= 0, got {cfg.steps}, {cfg.warmup}, "
            f"{cfg.check_steps}"
        )
    if cfg.batch_per_device is not None and cfg.batch_per_device < 1:
        raise ValueError(f"batch_per_device: expected >= 1, got {cfg.batch_per_device}")
    if cfg.global_batch is not None and (
        cfg.global_batch < 1 or any(cfg.global_batch % n for n in cfg.devices)
    ):
        raise ValueError(
            f"global_batch: expected a positive multiple of every device count {cfg.devices}, "
            f"got {cfg.global_batch}"
        )


def _memory(device) -> dict[str, int] | None:
    stats = device.memory_stats()  # None on CPU
    if not stats:
        return None
    return {k: int(stats[k]) for k in ("peak_bytes_in_use", "bytes_in_use", "bytes_limit") if k in stats}


def _compiled_memory(compiled) -> dict[str, int] | None:
    try:
        m = compiled.memory_analysis()
    except (NotImplementedError, RuntimeError):
        return None
    if m is None:
        return None
    keys = (
        "argument_size_in_bytes",
        "output_size_in_bytes",
        "alias_size_in_bytes",
        "temp_size_in_bytes",
        "generated_code_size_in_bytes",
    )
    return {k: int(getattr(m, k)) for k in keys if hasattr(m, k)}


def _jaxlib_version() -> str:
    return jaxlib.__version__


def _fmt(x, spec: str) -> str:
    width = int(spec.split(".")[0])
    return f"{x:{spec}}" if x is not None else f"{'-':>{width}}"


if __name__ == "__main__":
    main()
