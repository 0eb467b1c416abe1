"""Can the graft's own cross-attention find a task's target in its banks when it is told the answer?

    python -m benchmarks.analysis.bank_readout [--tasks touch_top] [--configs clean randomized] \
        [--fit-seeds 3100000:384] [--seeds 3000000:50] [--steps 600] [--arms frozen_cosine ...] [--out F]

Cost on one core of the 2-core CPU (pi05_mini's graft, 768 fit + 100 held-out frames): 2 min to render
the frames and run the backbone, then ~0.65 s a step for a frozen-bank arm and ~3.5 s for a trained one.

The upper bound of what the flow loss could teach the graft in a run (issue 12's "is there a learning
signal"): a fresh graft of the host preset (its bank builder and first grafted block, initialised as
benchmarks.run.train initialises them, on the shipped MiniRecon's frozen taps) reads its banks with one
learned query token, and a linear head on LayerNorm(Delta) regresses the target relative to the acting
end effector (Task.oracle_target, as benchmarks.analysis.diagnostics.probe_frames). LayerNorm makes the head
blind to the scale of W_O (init std 0.01), so what is measured is whether attention and values carry the
target, not how fast W_O grows. Trained with Adam on the MSE of the standardised target on the reset
frames of fit_seeds, scored on those of `seeds` (validation; never the test seeds): held-out R^2 and cm
error, and the primary-view attention mass on the target's 3x3 grid cells against uniform, every
eval_every steps.

Arms (ARMS; one switch each): cosine logits (the graft as trained today) or q.k/sqrt(hd) logits; the
logit gain starting at 3 (the paper) or at its clamp 8, or with the clamp raised to 100 and the gain
starting at 10 or 20 (frozen_cosine_gain10_clamp100, frozen_cosine_gain20_clamp100); the geometric logit
bias (GraftConfig.geometric_bias, the *_geometric_bias arms); Adam at 1e-3 or 10x; the bank builder frozen
at its init (its banks built once: cheap) or trained with the rest. The readout's one query token is a
constant, so the bias's query point is one fixed offset from the hand: it can favour a region, not follow
the target (in the policy, the action tokens that move it have read the observation).
References that need no training: the mean predictor; a float64 ridge (diagnostics.linear_probe) on
the fresh bank tokens averaged over the target's true 3x3 cells, i.e. what attention would read if it
found them; and selection_oracle, whether a linear score of one cell's token (fresh bank, or the raw
taps) picks those cells out at all. tests/test_bank_readout.py runs it at smoke size.
JSON: benchmarks/results/bank_readout/<out> (command, device, versions, date, curves).
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import platform
import sys
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
import tyro
from flax import nnx
from jaxtyping import Array, Float

from benchmarks import policy
from benchmarks.analysis.diagnostics import (
    _cell_masks,
    attention_stats,
    linear_probe,
    object_masks,
    probe_frames,
    target_cells,
)
from benchmarks.data.fileio import write_json
from benchmarks.tasks.seeds import VALIDATION_SEEDS
from graft_jax import geometry
from graft_jax.backbone import load_backbone
from graft_jax.bank import BankGeometry, bank_geometry
from graft_jax.contract import depth_mm_to_m
from graft_jax.graft import Graft, init_graft

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@dataclasses.dataclass(frozen=True)
class Arm:
    logit_scale: str = "cosine"  # graft_jax GraftConfig.logit_scale
    lr: float = 1e-3  # Adam peak (benchmarks.run.train's mini and suite presets use 1e-3)
    train_bank: bool = True  # False: the bank builder stays at its init, only attention and head train
    logit_gain_init: float = 3.0  # the paper's init
    logit_gain_max: float = 8.0  # the paper's clamp on the learned gain (min(g, g_max) scales the logits)
    geometric_bias: bool = False  # GraftConfig.geometric_bias: -||p_j - q_h||^2 / 2 sigma_h^2 on the logits
    geometric_sigma_init: float = 0.1  # its sigma's init, metres


ARMS: dict[str, Arm] = {
    "frozen_cosine": Arm(train_bank=False),
    "frozen_sqrt_head_dim": Arm(logit_scale="sqrt_head_dim", train_bank=False),
    "frozen_lr10": Arm(lr=1e-2, train_bank=False),
    "frozen_sqrt_head_dim_lr10": Arm(logit_scale="sqrt_head_dim", lr=1e-2, train_bank=False),
    # cosine logits starting at the clamp: a +-8 logit range from step 0 (Adam moves the gain ~lr a step)
    "frozen_cosine_gain8": Arm(logit_gain_init=8.0, train_bank=False),
    # the clamp 8 holds selection back: 50% of a softmax over 432 cells needs gain x margin >= ln 431 = 6.07
    "frozen_cosine_gain10_clamp100": Arm(logit_gain_init=10.0, logit_gain_max=100.0, train_bank=False),
    # the same, starting sharper still: gain 20 lets a cosine margin of 0.3 alone give the cell 50% mass
    "frozen_cosine_gain20_clamp100": Arm(logit_gain_init=20.0, logit_gain_max=100.0, train_bank=False),
    # the geometric logit bias (issue 38, step 2) at the paper's gain, and with the best clamp arm's
    "frozen_cosine_geometric_bias": Arm(geometric_bias=True, train_bank=False),
    "frozen_cosine_gain10_clamp100_geometric_bias": Arm(logit_gain_init=10.0, logit_gain_max=100.0,
                                                        geometric_bias=True, train_bank=False),
    # sigma 0.1 m leaves the cells far from the hands at exp(-12) of the nearest: a broad prior instead
    "frozen_cosine_geometric_bias_sigma05": Arm(geometric_bias=True, geometric_sigma_init=0.5,
                                                train_bank=False),
    "cosine": Arm(),  # the whole graft trains, as in benchmarks.run.train (a bank build per step: slow)
    "sqrt_head_dim": Arm(logit_scale="sqrt_head_dim"),
}


@dataclasses.dataclass(frozen=True)
class ReadoutArgs:
    tasks: tuple[str, ...] = ("touch_top",)
    configs: tuple[str, ...] = ("clean", "randomized")
    fit_seeds: str = "3100000:384"  # per task and config; above the validation range, below the test seeds
    seeds: str = VALIDATION_SEEDS  # held out; never the test seeds (probe_frames refuses them)
    host: str = "pi05_mini"  # a grafted host preset (hosts.PRESETS)
    backbone: str = "benchmarks/assets/minirecon_cpu"
    arms: tuple[str, ...] = tuple(ARMS)
    steps: int = 600
    batch: int = 32
    eval_every: int = 100
    block: int = 0  # which grafted block's cross-attention reads the banks
    seed: int = 0
    out: str | None = None  # default benchmarks/results/bank_readout/<tasks>.json


class Readout(nnx.Module):
    """A graft, one learned query token in the host's width, and a linear head on LayerNorm(Delta)."""

    def __init__(self, graft: Graft, host_width: int, block: int, *, rngs: nnx.Rngs):
        self.graft, self.block = graft, block
        self.query = nnx.Param(jax.random.normal(rngs.params(), (1, host_width)))
        self.norm = nnx.LayerNorm(host_width, use_bias=False, use_scale=False, rngs=rngs)
        self.head = nnx.Linear(host_width, 3, rngs=rngs)

    def __call__(
        self, banks: Float[Array, "b v p d"], geo: BankGeometry | None = None
    ) -> tuple[Float[Array, "b 3"], Float[Array, "b h 1 p"]]:
        kv = self.graft.bank_kv(banks, geo)
        H = jnp.broadcast_to(self.query[...][None], (banks.shape[0], *self.query.shape))
        delta = self.graft.delta(self.block, H, kv)[:, 0]
        return self.head(self.norm(delta)), self.graft.primary_attention(self.block, H, kv)


def banks_of(graft: Graft, data: dict[str, Any], idx: Array, frame) -> Float[Array, "b v p d"]:
    return graft.bank(tuple(t[idx] for t in data["taps"]), data["depth"][idx], data["K"][idx], data["T"][idx],
                      frame)


def inputs(frames, backbone, grid_hw, image_hw) -> dict[str, Any]:
    """Frozen taps, grid depth (m), intrinsics, poses and target cells of every frame (the bank's inputs)."""
    return {
        "taps": tuple(jnp.asarray(t) for t in policy.precompute_taps(backbone, frames["rgb"])),
        "depth": geometry.resample_depth_nearest(depth_mm_to_m(jnp.asarray(frames["depth_mm"])), grid_hw),
        "K": jnp.asarray(frames["K"], jnp.float32),
        "T": jnp.asarray(frames["T_cam_to_world"], jnp.float32),
        "cell": jnp.asarray(target_cells(frames["target"], frames["K"][:, 0], frames["T_cam_to_world"][:, 0],
                                         grid_hw, image_hw)["cell"]),
    }


def arm_graft_config(arm: Arm, gcfg):
    """gcfg with the arm's logit scale, gain init and clamp and geometric bias, in one replace
    (GraftConfig: init <= clamp)."""
    return dataclasses.replace(gcfg, logit_scale=arm.logit_scale, logit_gain_init=arm.logit_gain_init,
                               logit_gain_max=arm.logit_gain_max, geometric_bias=arm.geometric_bias,
                               geometric_sigma_init=arm.geometric_sigma_init)


def train_arm(arm: Arm, gcfg, host_width: int, frame, fit, held, y_fit, y_held, scale, a: ReadoutArgs):
    """(record, trained nnx.State): curves of held-out R^2, cm error and target attention for one arm.

    A frozen bank builder's banks are built once per frame (the bank build is most of a step's cost)."""
    g = arm_graft_config(arm, gcfg)
    model = Readout(init_graft(g, a.seed), host_width, a.block, rngs=nnx.Rngs(a.seed + 1))
    trainable = nnx.Param if arm.train_bank else nnx.All(nnx.Param, nnx.Not(nnx.PathContains("bank")))
    graphdef, params, rest = nnx.split(model, trainable, ...)
    if arm.geometric_bias:  # the cells' hand-relative points: fixed inputs, computed once per frame
        fit, held = ({**d, "geo": bank_geometry(d["depth"], d["K"], d["T"], g.bank)} for d in (fit, held))
    if not arm.train_bank:
        build = jax.jit(lambda p, d, i: banks_of(nnx.merge(graphdef, p, rest).graft, d, i, frame))
        fit, held = ({**d, "banks": _batched(lambda i, d=d: build(params, d, i), len(d["cell"]), a.batch)}
                     for d in (fit, held))
    tx = optax.chain(optax.clip_by_global_norm(1.0),
                     optax.adam(optax.linear_schedule(0.0, arm.lr, min(20, a.steps))))
    opt = tx.init(params)

    def forward(p, d, idx):
        m = nnx.merge(graphdef, p, rest)
        geo = jax.tree.map(lambda x: x[idx], d["geo"]) if "geo" in d else None
        return m(d["banks"][idx] if "banks" in d else banks_of(m.graft, d, idx, frame), geo)

    @jax.jit
    def step(params, opt, idx):
        loss = lambda p: jnp.mean(jnp.square(forward(p, fit, idx)[0] - y_fit[idx]))  # noqa: E731
        val, g = jax.value_and_grad(loss)(params)
        upd, opt = tx.update(g, opt, params)
        return optax.apply_updates(params, upd), opt, val

    @jax.jit
    def score(params, idx):
        pred, att = forward(params, held, idx)
        return (pred, *attention_stats(att, held["cell"][idx], gcfg.bank.grid_hw))

    def evaluate(params) -> dict[str, float]:
        pred, mass, mass_nbr, ent = _batched(lambda i: score(params, i), len(y_held), a.batch)
        ok = np.asarray(held["cell"]) >= 0
        y = np.asarray(y_held)
        return {"r2": r2(np.asarray(pred), y),
                "cm": float(100 * np.linalg.norm((np.asarray(pred) - y) * scale, axis=-1).mean()),
                "mass_3x3": float(np.asarray(mass_nbr)[ok].mean()),
                "mass_cell": float(np.asarray(mass)[ok].mean()),
                "entropy": float(np.asarray(ent)[ok].mean())}

    rng = np.random.default_rng(a.seed)
    curve, losses, t0 = [{"step": 0, **evaluate(params)}], [], time.time()
    for s in range(1, a.steps + 1):
        params, opt, val = step(params, opt, jnp.asarray(rng.integers(0, len(y_fit), a.batch)))
        losses.append(float(val))
        if s % a.eval_every == 0 or s == a.steps:
            loss = float(np.mean(losses[-a.eval_every:]))
            curve.append({"step": s, "train_loss": loss, **evaluate(params)})
            print(f"  step {s}: " + ", ".join(f"{k} {v:.4f}" for k, v in curve[-1].items() if k != "step"),
                  flush=True)
    rec = {"arm": dataclasses.asdict(arm), "curve": curve, "final": curve[-1],
           "wall_s": round(time.time() - t0, 1)}
    return rec, params


def _batched(fn, n: int, batch: int):
    """fn over index batches of one shape (the last padded with the last index), concatenated to n rows."""
    outs = [fn(jnp.minimum(jnp.arange(i, i + batch), n - 1)) for i in range(0, n, batch)]
    if isinstance(outs[0], tuple):
        return tuple(jnp.concatenate([o[k] for o in outs])[:n] for k in range(len(outs[0])))
    return jnp.concatenate(outs)[:n]


def r2(pred: Float[np.ndarray, "n k"], y: Float[np.ndarray, "n k"]) -> float:
    """Mean over axes of 1 - SSE / SST about the held-out mean (diagnostics.linear_probe's convention)."""
    return float(np.mean(1 - np.sum((pred - y) ** 2, 0) / np.sum((y - y.mean(0)) ** 2, 0)))


def oracle_cells(graft: Graft, frame, data, grid_hw, batch: int) -> Float[np.ndarray, "n d"]:
    """Fresh bank tokens of the primary view averaged over the target's true 3x3 cells (zeros out of view)."""
    @jax.jit
    def pooled(idx):
        nbr = _cell_masks(data["cell"][idx], grid_hw)[1]
        bank = banks_of(graft, data, idx, frame)[:, 0]
        return jnp.einsum("bpd,bp->bd", bank, nbr) / jnp.maximum(nbr.sum(-1, keepdims=True), 1.0)
    return np.asarray(_batched(pooled, len(data["cell"]), batch))


def selection_oracle(
    fit: Float[np.ndarray, "n p f"], fit_cell, held: Float[np.ndarray, "m p f"], held_cell, grid_hw,
    alpha: float = 1.0,
) -> dict[str, float]:
    """Could a linear key pick the target's cells? A float64 ridge of the 3x3 indicator on one cell's token
    (ridge_scores), fit on the fit frames and scored on the held-out ones (frames with the target in
    view): ROC AUC over all cells, and the fraction of the true cells among the k top-scored of each frame
    (k its number of true cells; chance k / P)."""
    def rows(x, cell):
        ok = np.asarray(cell) >= 0
        y = np.asarray(_cell_masks(jnp.asarray(cell[ok]), grid_hw)[1], np.float64)
        return np.asarray(x, np.float64)[ok], y
    X, y = rows(fit, fit_cell)
    Xh, yh = rows(held, held_cell)
    f = X.shape[-1]
    score = ridge_scores(X.reshape(-1, f), y.ravel(), Xh.reshape(-1, f), alpha).reshape(yh.shape)
    k = yh.sum(1).astype(int)
    top = [yh[i, np.argsort(-score[i])[: k[i]]].mean() for i in range(len(yh))]
    return {"auc": roc_auc(score.ravel(), yh.ravel() > 0), "top_k_hit": float(np.mean(top)),
            "chance_top_k": float((k / yh.shape[1]).mean()),
            "frames_fit": int(len(y)), "frames_held_out": int(len(yh))}


def distractor_oracle(
    fit: Float[np.ndarray, "n p f"], fit_masks, held: Float[np.ndarray, "m p f"], held_masks,
    alpha: float = 1.0,
) -> dict[str, float]:
    """Could a linear key tell the target from the distractors (not from the table)? The ridge of
    selection_oracle fit only on the cells of objects: 1 on the target's 3x3 cells, 0 on the active
    distractors' (diagnostics.object_masks, (target [n p], distractors [n d p])), on the frames showing
    both. Held out: ROC AUC of target cells against distractor cells, and how often the target's mean score
    beats every distractor's (chance 1 / (1 + distractors))."""
    def rows(x, masks):
        t, d = masks
        shown = d.sum(-1) > 0
        ok = (t.sum(-1) > 0) & shown.any(-1)
        return np.asarray(x, np.float64)[ok], t[ok], d[ok], shown[ok]
    X, t, d, _ = rows(fit, fit_masks)
    Xh, th, dh, shown = rows(held, held_masks)
    if not len(X) or not len(Xh):
        return {"frames_fit": int(len(X)), "frames_held_out": int(len(Xh))}
    on = (t + d.sum(1)) > 0
    w = ridge_scores(X[on], t[on], Xh.reshape(-1, Xh.shape[-1]), alpha).reshape(th.shape)
    on_h = (th + dh.sum(1)) > 0
    mean_t = (w * th).sum(-1) / th.sum(-1)
    mean_d = np.where(shown, (w[:, None] * dh).sum(-1) / np.maximum(dh.sum(-1), 1.0), -np.inf)
    return {"auc": roc_auc(w[on_h], th[on_h] > 0), "target_first": float(np.mean(mean_t > mean_d.max(-1))),
            "chance_first": float(np.mean(1.0 / (1.0 + shown.sum(-1)))),
            "frames_fit": int(len(X)), "frames_held_out": int(len(Xh))}


def ridge_scores(X: Float[np.ndarray, "r f"], y: Float[np.ndarray, " r"], Xh: Float[np.ndarray, "s f"],
                 alpha: float) -> Float[np.ndarray, " s"]:
    """Held-out scores of a float64 ridge of y on X (standardised with the fit statistics; penalty
    alpha * rows)."""
    f = X.shape[-1]
    mu, sd = X.mean(0), np.where(X.std(0) > 0, X.std(0), 1.0)
    Z = (X - mu) / sd
    w = np.linalg.solve(Z.T @ Z + alpha * len(Z) * np.eye(f), Z.T @ (y - y.mean()))
    return ((Xh - mu) / sd) @ w


def roc_auc(score: Float[np.ndarray, " s"], positive) -> float:
    """ROC AUC: the Mann-Whitney U of the positives' ranks (tied scores share their mean rank)."""
    _, group, counts = np.unique(score, return_inverse=True, return_counts=True)
    ranks = (np.cumsum(counts) - (counts - 1) / 2.0)[group.ravel()]
    pos = np.asarray(positive, bool)
    return float((ranks[pos].sum() - pos.sum() * (pos.sum() + 1) / 2) / (pos.sum() * (~pos).sum()))


def run(a: ReadoutArgs, command: str) -> dict[str, Any]:
    for name in a.arms:
        if name not in ARMS:
            raise ValueError(f"arms: unknown arm {name!r}; known: {sorted(ARMS)}")
    backbone = load_backbone(a.backbone)
    taps_c = tuple(int(c) for c in backbone.tap_channels)
    cfg = policy.host_config(a.host, tap_channels=taps_c)
    if cfg.graft is None:
        raise ValueError(f"host: {a.host!r} has no graft; use a grafted preset such as pi05_mini")
    gcfg, grid, image_hw = cfg.graft, cfg.graft.bank.grid_hw, tuple(cfg.image_hw)
    t0 = time.time()
    fit_frames = probe_frames(a.tasks, a.configs, a.fit_seeds, image_hw)
    held_frames = probe_frames(a.tasks, a.configs, a.seeds, image_hw)
    frame = policy.fit_frame_from(fit_frames, grid)
    fit, held = inputs(fit_frames, backbone, grid, image_hw), inputs(held_frames, backbone, grid, image_hw)
    mu, sd = fit_frames["rel"].mean(0), fit_frames["rel"].std(0)
    y_fit = jnp.asarray((fit_frames["rel"] - mu) / sd, jnp.float32)
    y_held = jnp.asarray((held_frames["rel"] - mu) / sd, jnp.float32)
    print(f"{len(y_fit)} fit / {len(y_held)} held-out frames, inputs in {time.time() - t0:.0f} s", flush=True)
    mean_cm = float(100 * np.linalg.norm(held_frames["rel"] - mu, axis=-1).mean())
    fresh = init_graft(gcfg, a.seed)
    oracle = linear_probe(oracle_cells(fresh, frame, fit, grid, a.batch),
                          fit_frames["rel"], seed=a.seed)  # its own held-out split of the fit frames
    primary = jax.jit(lambda i, d: banks_of(fresh, d, i, frame)[:, 0])
    sub = np.arange(0, len(y_fit), max(1, len(y_fit) // 256))  # 256 fit frames: rows x features in memory
    keys = {  # one cell's candidate key features, (fit frames, held-out frames) of the primary view
        "bank": (np.asarray(_batched(lambda i: primary(jnp.asarray(sub)[i], fit), len(sub), a.batch)),
                 np.asarray(_batched(lambda i: primary(i, held), len(y_held), a.batch))),
        "taps": (np.concatenate([np.asarray(t[sub][:, 0], np.float32) for t in fit["taps"]], -1),
                 np.concatenate([np.asarray(t[:, 0], np.float32) for t in held["taps"]], -1)),
    }
    fit_masks = tuple(m[sub] for m in object_masks(fit_frames, grid, image_hw))
    held_masks = object_masks(held_frames, grid, image_hw)
    select = {k: selection_oracle(f, np.asarray(fit["cell"])[sub], h, np.asarray(held["cell"]), grid)
              for k, (f, h) in keys.items()}
    distract = {k: distractor_oracle(f, fit_masks, h, held_masks) for k, (f, h) in keys.items()}
    print(f"selection oracle: {select}\ntarget vs distractors: {distract}", flush=True)
    arms = {}
    for name in a.arms:
        print(f"arm {name}", flush=True)
        arms[name], _ = train_arm(ARMS[name], gcfg, gcfg.host_width, frame, fit, held, y_fit, y_held, sd, a)
    nbr = np.asarray(_cell_masks(held["cell"], grid)[1]).sum(1)
    ok = np.asarray(held["cell"]) >= 0
    return {
        "what": "supervised attention readout of target - acting EE from a fresh graft's banks",
        "command": command, "args": dataclasses.asdict(a),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "device": f"{platform.node() or 'host'}: {os.cpu_count()} CPUs, {jax.devices()[0].device_kind}",
        "versions": {"python": platform.python_version(), "jax": jax.__version__},
        "frames": {"fit": len(y_fit), "held_out": len(y_held), "held_out_in_view": int(ok.sum())},
        "uniform_3x3": float(nbr[ok].mean() / gcfg.bank.num_tokens),
        "entropy_max": float(np.log(gcfg.bank.num_tokens)),
        "mean_predictor_cm": mean_cm,
        "oracle_cells_ridge": {k: v for k, v in oracle.items() if k not in ("coef", "intercept")},
        "selection_oracle": select,
        "distractor_oracle": distract,
        "arms": arms,
    }


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    a = tyro.cli(ReadoutArgs, args=argv)
    command = "python -m benchmarks.analysis.bank_readout " + " ".join(sys.argv[1:] if argv is None else argv)
    res = run(a, command)
    path = a.out or os.path.join(ROOT, "benchmarks", "results", "bank_readout", f"{'_'.join(a.tasks)}.json")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_json(path, res)
    print(f"mean predictor {res['mean_predictor_cm']:.2f} cm; oracle cells ridge R2 "
          f"{res['oracle_cells_ridge']['r2']:.3f}; uniform 3x3 mass {res['uniform_3x3']:.4f}")
    print(f"{'arm':<30}{'R2':>8}{'cm':>8}{'3x3 mass':>10}{'entropy':>9}")
    for name, r in res["arms"].items():
        f = r["final"]
        print(f"{name:<30}{f['r2']:>8.3f}{f['cm']:>8.2f}{f['mass_3x3']:>10.4f}{f['entropy']:>9.3f}")
    print(f"wrote {path}")
    return res


if __name__ == "__main__":
    main()
