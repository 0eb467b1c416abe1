"""Numeric checker of the bank-only invariant (Proposition 1, paper "Architectural verification").

Feeds zero banks and random nonzero banks, with random action states, through every grafted block (with
GraftConfig.geometric_bias, random cell geometry too, some cells invalid and one view wholly so):
  strict: zero banks must give Delta == 0.0 bitwise and nonzero banks Delta != 0, else a violation;
  paper:  the same numbers are reported as drift (a trained bias can emit a bank-independent constant).

    python -m graft_jax.invariant [--preset NAME] [--mode strict|paper] [--perturb STD]
    python -m graft_jax.invariant --checkpoint RUN_DIR [--step N] [--mode strict|paper]

prints a per-block table and exits 1 on a violation under the strict criterion. --checkpoint reads the
graft of a training run (python -m benchmarks.run.train; graft_jax.train.checkpoint.load_graft): its
architecture and dtype come from the checkpoint, and --mode picks only the criterion (default: the
checkpoint's mode). The check runs in the graft's own dtype (bank and action-state inputs too).
--perturb adds N(0, STD^2) noise to every parameter, standing in for trained weights.
Python API: check_invariant (used by tests and training). Must not import hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from graft_jax.bank import BankGeometry
from graft_jax.config import PRESETS, GraftConfig, preset
from graft_jax.graft import Graft, init_graft, zero_banks
from graft_jax.nnx_utils import jit_split
from graft_jax.train.checkpoint import load_graft


@dataclasses.dataclass(frozen=True)
class BlockReport:
    block: int
    max_abs_zero: float  # max |Delta| with zero banks
    bitwise_zero: bool  # every element of Delta is +0.0 (all bits zero)
    min_norm_nonzero: float  # min over samples of ||Delta||_F with random nonzero banks

    @property
    def ok(self) -> bool:
        return self.bitwise_zero and self.min_norm_nonzero > 0.0


@dataclasses.dataclass(frozen=True)
class InvariantReport:
    criterion: str  # "strict" (violations fail) or "paper" (drift reported)
    blocks: tuple[BlockReport, ...]
    dtype: str  # the graft's compute dtype, which the states and banks fed to it were cast to

    @property
    def passed(self) -> bool:
        return self.criterion == "paper" or all(b.ok for b in self.blocks)

    @property
    def drift(self) -> float:
        return max(b.max_abs_zero for b in self.blocks)

    def table(self) -> str:
        lines = [
            f"{'block':>5}  {'max|Delta| zero banks':>22}  {'bitwise 0':>9}  "
            f"{'min||Delta|| nonzero banks':>27}  status"
        ]
        for b in self.blocks:
            status = "ok" if b.ok else ("VIOLATION" if self.criterion == "strict" else "drift")
            lines.append(
                f"{b.block:>5}  {b.max_abs_zero:>22.3e}  {str(b.bitwise_zero):>9}  "
                f"{b.min_norm_nonzero:>27.3e}  {status}"
            )
        verdict = "PASS" if self.passed else "FAIL"
        drift = f"max drift with zero banks {self.drift:.3e}"
        lines.append(f"criterion {self.criterion}: {verdict} ({drift}) in {self.dtype}")
        return "\n".join(lines)


def check_invariant(
    graft: Graft | nnx.State,
    cfg: GraftConfig,
    key: jax.Array | int,
    *,
    batch: int = 2,
    tokens: int = 8,
    criterion: str | None = None,
) -> InvariantReport:
    """Per grafted block: max |Delta| with zero banks and min ||Delta|| with random banks.

    graft is a Graft or the nnx.State of one built from cfg (it then computes in its parameters' dtype);
    key (a PRNG key or an int) seeds the random states and banks; criterion defaults to cfg.mode. The
    states and banks are drawn in float32 and cast to the graft's compute dtype.
    """
    criterion = criterion or cfg.mode
    if criterion not in ("strict", "paper"):
        raise ValueError(f"criterion: expected 'strict' or 'paper', got {criterion!r}")
    if isinstance(graft, nnx.State):
        dtypes = sorted({np.dtype(x.dtype).name for x in jax.tree.leaves(graft)})
        if len(dtypes) != 1:
            raise ValueError(f"graft: a state whose parameters share one dtype, got {dtypes}")
        pd = jnp.dtype(dtypes[0])
        make = lambda: Graft(cfg, rngs=nnx.Rngs(0), dtype=pd, param_dtype=pd)  # noqa: E731
        graphdef = nnx.graphdef(nnx.eval_shape(make))
        graft = nnx.merge(graphdef, graft)
    run, state = jit_split(_all_deltas, graft)
    seed = key if isinstance(key, int) else int(np.asarray(jax.random.key_data(key)).ravel()[-1])
    rng = np.random.default_rng(seed)  # host RNG: no PRNG kernels to compile for a one-off check
    dt = graft.dtype
    H = jnp.asarray(rng.standard_normal((batch, tokens, cfg.host_width), np.float32).astype(np.dtype(dt)))
    banks = jnp.asarray(
        rng.standard_normal((batch, cfg.num_views, cfg.bank.num_tokens, cfg.width), np.float32)
    )
    geo = random_geometry(cfg, rng, batch) if cfg.geometric_bias else None
    zero = np.asarray(run(state, H, zero_banks(cfg, batch, dt), geo).astype(jnp.float32))
    nonzero = np.asarray(run(state, H, banks.astype(dt), geo).astype(jnp.float32))
    rows = tuple(
        BlockReport(
            block=i,
            max_abs_zero=float(np.max(np.abs(zero[i]))),
            bitwise_zero=bool(np.all(zero[i].view(np.uint32) == 0)),  # exact upcast keeps the bits of 0
            min_norm_nonzero=float(np.min(np.sqrt(np.sum(nonzero[i].astype(np.float64) ** 2, axis=(1, 2))))),
        )
        for i in range(cfg.num_blocks)
    )
    return InvariantReport(criterion=criterion, blocks=rows, dtype=jnp.dtype(dt).name)


def random_geometry(cfg: GraftConfig, rng: np.random.Generator, batch: int) -> BankGeometry:
    """Cell points ~ N(0, 0.3^2) m about the hands, a fifth of the cells invalid and every cell of sample
    0's last view (the masked softmax's all-invalid case): the geometric bias at its edges."""
    b = cfg.bank
    points = rng.normal(0.0, 0.3, (batch, b.num_views, b.num_tokens, b.num_anchors, 3)).astype(np.float32)
    valid = rng.random((batch, b.num_views, b.num_tokens)) > 0.2
    valid[0, -1] = False
    return BankGeometry(points=jnp.asarray(points), valid=jnp.asarray(valid))


def perturb_params(graft: Graft, seed: int, std: float) -> Graft:
    """A copy of graft with N(0, std^2) added to every parameter (stand-in for trained weights).

    Noise comes from NumPy on the host: no PRNG kernels to compile, any model size.
    """
    rng = np.random.default_rng(seed)
    graphdef, state = nnx.split(graft)
    leaves, treedef = jax.tree.flatten(state)
    noisy = [
        jax.device_put(
            (np.asarray(x, np.float32) + std * rng.standard_normal(x.shape, np.float32)).astype(
                np.dtype(x.dtype)
            )
        )
        for x in leaves
    ]
    return nnx.merge(graphdef, jax.tree.unflatten(treedef, noisy))


def random_graft(cfg: GraftConfig, seed: int, std: float = 0.3, dtype=jnp.float32) -> Graft:
    """A Graft whose every parameter is random: norm scales and logit gains ~ 1 + N(0, std^2), the rest
    ~ N(0, std^2). Proposition 1 claims the invariant for any weights, so tests use these, not only init."""
    make = lambda: Graft(cfg, rngs=nnx.Rngs(0), dtype=dtype, param_dtype=dtype)  # noqa: E731
    graphdef, abstract = nnx.split(nnx.eval_shape(make))
    leaves, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    base = [np.full(x.shape, 1.0 if _is_scale(path) else 0.0, np.dtype(x.dtype)) for path, x in leaves]
    return perturb_params(nnx.merge(graphdef, jax.tree.unflatten(treedef, base)), seed, std)


def _is_scale(path) -> bool:
    name = str(
        getattr(path[-2] if len(path) > 1 and str(path[-1]).endswith("value") else path[-1], "key", "")
    )
    return name.endswith("scale") or name.endswith("gain")


def _all_deltas(graft: Graft, H, banks, geo: BankGeometry | None) -> jax.Array:
    kv = graft.bank_kv(banks, geo)
    return jnp.stack([graft.delta(i, H, kv) for i in range(graft.cfg.num_blocks)])


@dataclasses.dataclass(frozen=True)
class InvariantArgs:
    """Check the bank-only invariant (Proposition 1) block by block."""

    preset: Literal[tuple(sorted(PRESETS))] = "pi05"  # type: ignore[valid-type]
    mode: Literal["strict", "paper"] | None = None
    """fresh params: architecture and criterion (default strict); checkpoint: criterion only"""
    checkpoint: str | None = None
    """run directory of a grafted training run (holding checkpoints/, as benchmarks.run.train writes)"""
    step: int | None = None
    """checkpoint step of the run (default: its latest)"""
    perturb: float = 0.0
    """add N(0, STD^2) to every parameter first"""
    seed: int = 0
    batch: int = 2
    tokens: int = 8


def main(argv=None) -> int:
    import tyro  # the CLI's parser (the [bench] extra); check_invariant needs only the core install

    args = tyro.cli(InvariantArgs, args=argv)
    if args.checkpoint:
        graft, cfg, _ = load_graft(args.checkpoint, args.step)
        step = "latest step" if args.step is None else f"step {args.step}"
        params = jnp.dtype(jax.tree.leaves(nnx.state(graft, nnx.Param))[0].dtype).name
        source = (f"checkpoint {args.checkpoint}, {step} (mode {cfg.mode}, {cfg.num_blocks} blocks, "
                  f"{params} params)")
    else:
        if args.step is not None:
            raise ValueError("step: only with --checkpoint RUN_DIR")
        cfg = preset(args.preset, mode=args.mode or "strict")
        graft = init_graft(cfg, seed=args.seed)
        source = f"fresh params, preset {args.preset} (mode {cfg.mode})"
    if args.perturb:
        graft = perturb_params(graft, args.seed + 1, args.perturb)
    report = check_invariant(
        graft, cfg, args.seed, batch=args.batch, tokens=args.tokens, criterion=args.mode or cfg.mode
    )
    print(f"bank-only invariant: {source}, perturb {args.perturb}")
    print(report.table())
    return 0 if report.passed else 1


if __name__ == "__main__":
    raise SystemExit(main())
