"""Why (or whether) the graft helps: three diagnostics of a trained graft run, measured and plotted.

    python -m benchmarks.analysis.diagnostics --run-dir runs/X [--seeds 3000000:50] [--tasks touch_top ...]
        [--configs clean randomized] [--num-steps 10] [--pictures 4]
        [--out benchmarks/results/X/diagnostics.json]

writes the JSON (command, device, date, numbers), a three-panel PNG beside it (diagnostics.png) and, unless
--pictures 0, one attention picture per kept checkpoint (diagnostics_attention_step<STEP>.png, item 4: the
JSON's name, then _attention_step). From Python, after training: ``run(run_dir, out_json)`` does the same;
or ``diagnose(run_dir, probe_frames(tasks, configs, VALIDATION_SEEDS, image_hw))`` then ``plot(diag,
png_path)`` and ``plot_attention(diag, frames, prefix)``.

Frames are episode resets (step 0) rendered from the MJX env on validation seeds (never TEST_SEEDS),
with the privileged target of each task (Task.oracle_target) and both end effectors; rel = target - acting EE.
1. readout: held-out R^2 of a float64 ridge probe (linear_probe) of rel from the graft's bank tokens
   vs from the host's prefix tokens (trunk outputs the action expert attends to, and the raw prefix
   embeddings), all pooled alike (pool_tokens: mean and max over tokens, concatenated).
2. delta_ratio: ||Delta|| / ||H|| per grafted block (H the action states entering the block, Delta the
   graft's update before kappa), mean over action tokens, Euler steps and frames, for every checkpoint
   benchmarks.run.train kept (its CheckpointManager keeps the last `keep` = 2 saves by default).
3. attention_on_target: the primary-view (overhead) attention of each grafted block and head, re-run
   by graft.view_attention (its primary slice) on the captured H: mass on the target's grid cell and its 3x3
   neighbourhood vs the uniform baseline (cells / P), entropy vs ln P.
4. pictures: for `pictures` frames (default 4, evenly spaced over the rendered ones), every grafted
   block's attention over each view's grid (graft.view_attention: the primary and the auxiliary wrist
   views), mean over heads, action tokens and Euler steps, overlaid on that view's RGB (nearest
   upsampling, colour = attention / uniform on one scale for every checkpoint of the run), the target's
   3x3 cells outlined on the primary view; one PNG per kept checkpoint, so attention sharpening (or not)
   over training shows. The JSON keeps each PNG's path, the frames, the maps drawn and the layout.
H, Delta and the attention are taken along the host's own sampler: num_steps Euler steps from
N(0, I) noise of a fixed key, kappa = 1 (evaluation), the host's encode (hosts.encode) and bank K/V.
Cost: one pass of the sampler per kept checkpoint over the frames, plus rendering them once. Measured on
the loaded 2-core CPU box, pi05_mini, 10 Euler steps: ~30 s compile, then ~10 s per 32 frames and
checkpoint (so ~5 min for 5 tasks x 2 configs x 50 seeds and 2 checkpoints), ~10 s per task and config
to render.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import json
import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from jaxtyping import Array, Bool, Float, Int

import hosts
from benchmarks import policy
from benchmarks.analysis.attention_pictures import PICTURE_CMAP, PICTURE_SCALE, attention_overlay
from benchmarks.analysis.report import save_figure
from benchmarks.data.fileio import atomic_open, write_json
from benchmarks.policy import cell_masks as _cell_masks
from benchmarks.policy import load_policy, target_cells
from benchmarks.run.evaluate import seed_batches
from benchmarks.tasks import TASKS, batched_env
from benchmarks.tasks.seeds import TEST_SEEDS, VALIDATION_SEEDS, resolve_seeds
from graft_jax.contract import VIEW_NAMES
from graft_jax.train import CheckpointManager, fingerprint

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
ALPHAS = np.logspace(-8, 4, 25)  # ridge strengths per training sample, on standardised features


# Every expert starts with the left arm (0) on what the instruction is about (Task.oracle_target: the box
# top to touch, the cube to place or stack, the first cube ranked, the block handed over).
ACTING_ARM = 0


def probe_frames(
    tasks: Sequence[str], configs: Sequence[str], seeds: str = VALIDATION_SEEDS, image_hw=(72, 96)
) -> dict[str, Any]:
    """Reset frames of every task x config x seed, in benchmarks.policy.to_batch layout plus privileged
    geometry: target [N 3], ee [N 2 3] (left, right TCP), arm [N], rel [N 3] = target - ee[arm] (metres),
    distractors [N D 3] (every distractor slot's body centre; D = the most slots of any part) with
    distractor_on [N D] (active in this scene: the Randomized config's 1-3), and task / config / seed."""
    test_lo, test_n = (int(x) for x in TEST_SEEDS.split(":"))
    parts = []
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ValueError(f"tasks: unknown {unknown}; known: {sorted(TASKS)}")
    arm = ACTING_ARM
    for task in tasks:
        for config in configs:
            s = resolve_seeds(task, config, seeds)
            if any(test_lo <= x < test_lo + test_n for x in s):
                raise ValueError(f"seeds: {seeds!r} reaches the test seeds {TEST_SEEDS}; use validation")
            sim = batched_env(task, config, tuple(image_hw))
            env, n, batches = sim.env, len(s), []
            for b in seed_batches(s):  # the evaluation's batch shapes: its reset/observe compiles serve here
                state = sim.reset(jnp.stack([jax.random.PRNGKey(x) for x in b]))
                batches.append({k: np.asarray(v) for k, v in sim.observe(state).items()}
                               | {"target": np.asarray(sim.oracle_target(state)),
                                  "distractors": np.asarray(state.data.xpos[:, env.world.dis_body]),
                                  # an inactive distractor's parking weld is on (benchmarks.sim.task)
                                  "distractor_on": ~np.asarray(state.data.eq_active[:, env.world.dis_eq])})
            raw = {k: np.concatenate([b[k] for b in batches])[:n] for k in batches[0]}
            target = raw.pop("target").astype(np.float64)
            ee = np.stack([raw["state"][:, 0:3], raw["state"][:, 4:7]], 1).astype(np.float64)
            raw |= {"target": target, "ee": ee, "arm": np.full(n, arm), "rel": target - ee[:, arm],
                    "seed": np.asarray(s), "instruction": [env.instruction] * n, "task": [task] * n,
                    "config": [config] * n}
            parts.append(raw)
    slots = max(p["distractors"].shape[1] for p in parts)  # pad the parts without distractors (Clean)
    for p in parts:
        pad = ((0, 0), (0, slots - p["distractors"].shape[1]))
        p["distractors"] = np.pad(p["distractors"].astype(np.float64), (*pad, (0, 0)))
        p["distractor_on"] = np.pad(p["distractor_on"], pad)
    return {k: _concat([p[k] for p in parts]) for k in parts[0]}


def linear_probe(
    features: Float[np.ndarray, "n f"],
    targets: Float[np.ndarray, "n k"],
    *,
    test_fraction: float = 0.25,
    folds: int = 5,
    alphas: Sequence[float] = tuple(ALPHAS),
    seed: int = 0,
) -> dict[str, Any]:
    """Held-out R^2 of a float64 ridge regression features -> targets.

    Deterministic split (a permutation of seed): test_fraction held out; the ridge strength (penalty
    alpha * n_train * |W|^2 on features standardised with training statistics, intercept free) is the
    alpha of least k-fold CV error on the training split only. r2 is the mean of the per-axis
    1 - SSE / SST (SST about the held-out mean); coef [f k] and intercept [k] are in input units.
    """
    X, Y = np.asarray(features, np.float64), np.asarray(targets, np.float64)
    if X.ndim != 2 or Y.ndim != 2 or len(X) != len(Y):
        raise ValueError(f"features/targets: expected [n, f] and [n, k] with one n, got {X.shape}, {Y.shape}")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
        raise ValueError("features/targets: expected finite values, got NaN or inf")
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction: expected a fraction in (0, 1), got {test_fraction}")
    n_test = int(round(len(X) * test_fraction))
    if folds < 2 or n_test < 2 or len(X) - n_test < 2 * folds:
        raise ValueError(f"features: {len(X)} samples are too few for {folds}-fold CV and a held-out split")
    perm = np.random.default_rng(seed).permutation(len(X))
    test, train = perm[:n_test], perm[n_test:]
    fold = np.arange(len(train)) % folds
    cv = np.zeros(len(alphas))
    for f in range(folds):
        fit, val = train[fold != f], train[fold == f]
        for a, (W, b) in enumerate(_ridge(X[fit], Y[fit], alphas)):
            cv[a] += np.sum(np.square(X[val] @ W + b - Y[val]))
    best = int(np.argmin(cv))
    W, b = _ridge(X[train], Y[train], [alphas[best]])[0]
    res = np.sum(np.square(X[test] @ W + b - Y[test]), axis=0)
    tot = np.sum(np.square(Y[test] - Y[test].mean(0)), axis=0)
    r2 = 1.0 - res / tot
    return {"r2": float(r2.mean()), "r2_axes": r2.tolist(), "alpha": float(alphas[best]),
            "n_train": len(train), "n_test": n_test, "coef": W, "intercept": b}


def pool_tokens(
    tokens: Float[Array, "b t f"], mask: Bool[Array, "b t"] | None = None
) -> Float[Array, "b 2f"]:
    """[mean ; max] over the valid tokens: one fixed-size summary for banks and prefixes alike."""
    x = tokens.astype(jnp.float32)
    m = jnp.ones(x.shape[:2], bool) if mask is None else mask
    mean = jnp.sum(jnp.where(m[..., None], x, 0.0), 1) / jnp.maximum(jnp.sum(m, 1), 1)[:, None]
    return jnp.concatenate([mean, jnp.max(jnp.where(m[..., None], x, -jnp.inf), 1)], -1)


def attention_stats(
    probs: Float[Array, "b h t p"], cell: Int[Array, " b"], grid_hw: tuple[int, int]
) -> tuple[Float[Array, "b h t"], Float[Array, "b h t"], Float[Array, "b h t"]]:
    """(mass on the cell, mass on its 3x3 neighbourhood clipped to the grid, entropy in nats) per row."""
    onehot, nbr = _cell_masks(cell, grid_hw)
    mass = jnp.einsum("bhtp,bp->bht", probs, onehot)
    mass_nbr = jnp.einsum("bhtp,bp->bht", probs, nbr)
    ent = -jnp.sum(jnp.where(probs > 0, probs * jnp.log(jnp.where(probs > 0, probs, 1.0)), 0.0), -1)
    return mass, mass_nbr, ent


def delta_ratio(run_dir: str, frames: Mapping[str, Any], **kw) -> dict[str, Any]:
    """{"steps": kept checkpoint steps, "ratio": {step: [M] per grafted block}, "blocks", "note"}."""
    return diagnose(run_dir, frames, parts=("delta_ratio",), **kw)["delta_ratio"]


def attention_on_target(run_dir: str, frames: Mapping[str, Any], **kw) -> dict[str, Any]:
    """Primary-view attention on the target cell vs uniform, per grafted block and head (last checkpoint)."""
    return diagnose(run_dir, frames, parts=("attention",), **kw)["attention"]


def readout(run_dir: str, frames: Mapping[str, Any], **kw) -> dict[str, Any]:
    """linear_probe of frames["rel"] from pooled bank / prefix tokens of the last checkpoint."""
    return diagnose(run_dir, frames, parts=("readout",), **kw)["readout"]


def diagnose(
    run_dir: str,
    frames: Mapping[str, Any],
    *,
    parts: Sequence[str] = ("readout", "delta_ratio", "attention", "pictures"),
    num_steps: int | None = None,
    batch_size: int = 32,
    seed: int = 0,
    pictures: int = 4,
) -> dict[str, Any]:
    """The diagnostics of a grafted run on frames (probe_frames), one sampler pass per checkpoint.

    "pictures" (with pictures > 0 frames): the maps plot_attention draws, per kept checkpoint."""
    ckpt = CheckpointManager(os.path.join(run_dir, "checkpoints"))
    pictures = pictures if "pictures" in parts else 0
    steps = ckpt.all_steps() if "delta_ratio" in parts or pictures > 0 else [ckpt.latest_step()]
    last = load_policy(run_dir)
    if not last.grafted:
        raise ValueError(f"run_dir: {run_dir} is an ungrafted base; the diagnostics need a graft run")
    pols = [load_policy(run_dir, s, backbone=last.backbone) for s in steps[:-1]] + [last]
    per = measure(pols, frames, num_steps=num_steps, batch_size=batch_size, seed=seed)
    g = last.host_cfg.graft
    blocks = list(last.host_cfg.grafted_blocks)
    out: dict[str, Any] = {"run_dir": run_dir, "frames": len(frames["rel"]), "blocks": blocks,
                           "num_steps": num_steps or last.host_cfg.num_steps}
    if "readout" in parts:
        rel = frames["rel"]
        out["readout"] = {"target": "target - acting end effector, xyz (m)",
                          **{k: _public(linear_probe(per[-1][k], rel, seed=seed))
                             for k in ("bank", "prefix_out", "prefix_embed")}}
    if "delta_ratio" in parts:
        cfg = last.meta["config"]
        note = (f"checkpoints kept: {steps} (benchmarks.run.train keeps the last {cfg.get('keep')} saves, "
                f"one every {cfg.get('save_interval')} steps)")
        if len(steps) == 1:
            note += "; only the last is kept, so the curve is one point"
        ratio = {str(s): p["ratio"].mean(0).tolist() for s, p in zip(steps, per, strict=True)}
        out["delta_ratio"] = {"steps": steps, "blocks": blocks, "note": note, "ratio": ratio}
    if "attention" in parts:
        cells = target_cells(frames["target"], frames["K"][:, 0], frames["T_cam_to_world"][:, 0],
                             g.bank.grid_hw, last.host_cfg.image_hw)
        ok, p_tok = cells["in_view"], g.bank.num_tokens
        nbr = np.asarray(_cell_masks(jnp.asarray(cells["cell"]), g.bank.grid_hw)[1], np.float64).sum(1)
        mean = lambda x: (x[ok].mean(0).tolist() if ok.any() else None)  # over frames in view: [M, h]
        objects = object_masks(frames, g.bank.grid_hw, last.host_cfg.image_hw)
        out["attention"] = {
            "step": steps[-1], "blocks": blocks, "num_tokens": p_tok, "frames_in_view": int(ok.sum()),
            "mass_cell": mean(per[-1]["mass_cell"]), "mass_3x3": mean(per[-1]["mass_3x3"]),
            "uniform_cell": 1.0 / p_tok, "uniform_3x3": float(nbr[ok].mean() / p_tok) if ok.any() else None,
            "entropy": mean(per[-1]["entropy"]), "entropy_max": float(np.log(p_tok)),
            "distractors": distractor_attention(per[-1]["view_attention"][:, :, 0], *objects),
        }
    if pictures > 0:
        out["pictures"] = _pictures(frames, steps, per, blocks, g.bank.grid_hw, last.host_cfg.image_hw,
                                    pictures)
    return out


def object_masks(
    frames: Mapping[str, Any], grid_hw: tuple[int, int], image_hw: tuple[int, int]
) -> tuple[Float[np.ndarray, "n p"], Float[np.ndarray, "n d p"]]:
    """Primary-view 3x3 cell masks of the target and of each active distractor (zeros when out of view or
    inactive); a distractor's cells that are also the target's are left out of its mask."""
    n, d = frames["distractor_on"].shape
    rep = lambda x: np.repeat(np.asarray(x)[:, None], d, 1).reshape(n * d, *np.shape(x)[1:])  # noqa: E731
    K, T = frames["K"][:, 0], frames["T_cam_to_world"][:, 0]
    target = np.asarray(_cell_masks(jnp.asarray(target_cells(frames["target"], K, T, grid_hw,
                                                             image_hw)["cell"]), grid_hw)[1], np.float64)
    if d == 0:
        return target, np.zeros((n, 0, target.shape[1]))
    cells = target_cells(frames["distractors"].reshape(n * d, 3), rep(K), rep(T), grid_hw, image_hw)["cell"]
    dis = np.asarray(_cell_masks(jnp.asarray(cells), grid_hw)[1], np.float64).reshape(n, d, -1)
    return target, dis * frames["distractor_on"][:, :, None] * (1.0 - target[:, None])


def distractor_attention(
    probs: Float[np.ndarray, "n m p"], target: Float[np.ndarray, "n p"], dis: Float[np.ndarray, "n d p"]
) -> dict[str, Any]:
    """Does the attention find the target or any object? On the frames with the target and >= 1 distractor
    in view, per grafted block: the mass on the target's 3x3 cells, the mean mass on one distractor's, and
    how often the target's cells get more attention per cell than every distractor's (chance: 1 / (1 +
    distractors); per cell because a mask clipped at the grid's edge has fewer cells)."""
    shown = dis.sum(-1) > 0  # [n d]
    ok = (target.sum(-1) > 0) & shown.any(-1)
    if not ok.any():
        return {"frames": 0}
    target, dis, shown = target[ok], dis[ok], shown[ok]
    m_t = np.einsum("nmp,np->nm", probs[ok], target)
    m_d = np.einsum("nmp,ndp->nmd", probs[ok], dis)
    per_dis = (m_d * shown[:, None]).sum(-1) / shown.sum(-1)[:, None]
    dens_d = m_d / np.maximum(dis.sum(-1), 1.0)[:, None]
    best = np.where(shown[:, None], dens_d, -1.0).max(-1)
    m_t_dens = m_t / target.sum(-1)[:, None]
    return {"frames": int(ok.sum()), "mass_3x3_target": m_t.mean(0).tolist(),
            "mass_3x3_per_distractor": per_dis.mean(0).tolist(),
            "target_first": (m_t_dens > best).mean(0).tolist(),
            "chance_first": float((1.0 / (1.0 + shown.sum(-1))).mean())}


def picture_frames(n_frames: int, pictures: int) -> list[int]:
    """Indices of `pictures` frames evenly spaced over n_frames (first and last included): over the
    tasks x configs x seeds order of probe_frames, so several tasks show."""
    return sorted({int(i) for i in np.rint(np.linspace(0, n_frames - 1, min(pictures, n_frames)))})


def measure(
    pols: Sequence[Any],
    frames: Mapping[str, Any],
    *,
    num_steps: int | None = None,
    batch_size: int = 32,
    seed: int = 0,
    states: bool = False,
) -> list[dict[str, np.ndarray]]:
    """Per frame, for each LoadedPolicy (checkpoints of one run): ratio [N M], mass_cell / mass_3x3 /
    entropy [N M h] (means over Euler steps and action tokens), view_attention [N M V P] (every view's
    attention, mean over heads, action tokens and Euler steps), pooled bank / prefix_out / prefix_embed
    features; states=True adds the captured H and delta [S M N t D] (small N only)."""
    cfg = pols[0].host_cfg
    steps = num_steps or cfg.num_steps
    n = len(frames["rel"])
    cells = target_cells(frames["target"], frames["K"][:, 0], frames["T_cam_to_world"][:, 0],
                         cfg.graft.bank.grid_hw, cfg.image_hw)["cell"]
    key = jax.random.PRNGKey(seed)
    outs: list[list[dict]] = [[] for _ in pols]
    for b0 in range(0, n, batch_size):
        idx = np.minimum(np.arange(b0, b0 + batch_size), n - 1)  # pad with the last frame: one shape
        raw = {k: (np.asarray(v)[idx] if not isinstance(v, list) else [v[i] for i in idx])
               for k, v in frames.items()}
        frozen = pols[0].frozen(raw["rgb"])  # the frozen backbone is shared by every checkpoint
        noise = jax.random.normal(jax.random.fold_in(key, b0), (len(idx), cfg.horizon, cfg.action_dim))
        for out, pol in zip(outs, pols, strict=True):
            obs, _ = policy.to_batch(raw, cfg, pol.norm, *frozen)
            res = _measure_batch(pol.graphdef, pol.params, obs, noise, jnp.asarray(cells[idx]), steps)
            keep = min(batch_size, n - b0)
            out.append({k: np.asarray(v)[:, :, :keep] if k in ("H", "delta") else np.asarray(v)[:keep]
                        for k, v in res.items() if states or k not in ("H", "delta")})
    return [{k: np.concatenate([r[k] for r in out], axis=2 if k in ("H", "delta") else 0) for k in out[0]}
            for out in outs]


@functools.partial(jax.jit, static_argnums=(0, 5))
def _measure_batch(graphdef, params, obs, noise, cells, num_steps: int):
    """The host's Euler sampler with the graft's (H, Delta) captured before every grafted block.

    H and Delta always come back (one compile; a batch's are small), measure keeps them on request."""
    model = policy.merge(graphdef, params)
    grid = model.cfg.graft.bank.grid_hw
    ctx = hosts.encode(model, obs)
    banks = hosts.make_banks(model, obs, "graft")
    kv = hosts.bank_kv(model, obs, banks)  # as the sampler's (an oracle's weights included)
    b = noise.shape[0]
    kappa, dt = jnp.ones((b,), jnp.float32), -1.0 / num_steps

    def step(carry, _):  # one step of the host's sampler (hosts.core.flow.euler)
        x, t = carry
        cap: list = []
        v = hosts.velocity(model, ctx, x, jnp.broadcast_to(t, (b,)), kv, kappa, capture=cap)
        H, D = jnp.stack([c[0] for c in cap]), jnp.stack([c[1] for c in cap])  # [M b t D]
        views = [model.graft.view_attention(i, c[0], kv) for i, c in enumerate(cap)]  # M x [b V h t p]
        att = [attention_stats(w[:, 0], cells, grid) for w in views]  # the primary view's heads
        stats = [jnp.stack([a[k] for a in att]).mean(-1) for k in range(3)]  # [M b h], mean over tokens
        maps = jnp.stack([w.mean((2, 3)) for w in views])  # [M b V p], mean over heads and tokens
        return (x + dt * v.astype(x.dtype), t + dt), (H, D, maps, *stats)

    _, (H, D, maps, mass, mass_nbr, ent) = jax.lax.scan(step, (noise, jnp.float32(1.0)), None,
                                                        length=num_steps)
    f32 = lambda x: x.astype(jnp.float32)
    ratio = jnp.linalg.norm(f32(D), axis=-1) / jnp.linalg.norm(f32(H), axis=-1)  # [S M b t]
    swap = lambda x: jnp.moveaxis(f32(x).mean(0), 1, 0)  # [S M b ...] -> [b M ...], mean over steps
    out = {
        "ratio": swap(ratio.mean(-1)), "mass_cell": swap(mass), "mass_3x3": swap(mass_nbr),
        "entropy": swap(ent), "view_attention": swap(maps),
        "bank": pool_tokens(banks.reshape(b, -1, banks.shape[-1])),
        **{name: pool_tokens(tokens, mask) for name, (tokens, mask) in ctx.probes.items()},
        "H": f32(H), "delta": f32(D),
    }
    return out


def plot(diag: Mapping[str, Any], path: str) -> str | None:
    """One PNG, three panels: probe R^2 bank vs prefix; ||Delta||/||H|| over training; attention on target."""
    try:
        import matplotlib
    except ImportError:
        print("plot: matplotlib is not installed (a dev dependency); skipped", path)
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: optional dependency

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), dpi=130)
    ax = axes[0]
    ro = diag["readout"]
    labels = ["x", "y", "z", "mean"]
    for k, (name, colour) in enumerate((("bank", "#5a9e6f"), ("prefix_out", "#c8674a"),
                                        ("prefix_embed", "#d9a38f"))):
        vals = [*ro[name]["r2_axes"], ro[name]["r2"]]
        ax.bar(np.arange(4) + (k - 1) * 0.27, vals, width=0.27, color=colour, label=name)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xticks(range(4), labels)
    ax.set_ylabel("held-out R$^2$")
    ax.set_title("readout of target - EE (ridge probe)", fontsize=9)
    ax.legend(frameon=False, fontsize=7)
    ax = axes[1]
    dr = diag["delta_ratio"]
    for i, blk in enumerate(dr["blocks"]):
        ax.plot(dr["steps"], [dr["ratio"][str(s)][i] for s in dr["steps"]], "o-", label=f"block {blk}")
    ax.set_xlabel("training step")
    ax.set_ylabel("||Δ|| / ||H||")
    ax.set_title(f"graft update size ({len(dr['steps'])} kept checkpoints)", fontsize=9)
    ax.legend(frameon=False, fontsize=7)
    ax = axes[2]
    at = diag["attention"]
    if at["mass_cell"] is None:
        ax.text(0.5, 0.5, "target never in the overhead view", ha="center", transform=ax.transAxes)
    else:
        heads = len(at["mass_cell"][0])
        names = [f"b{blk}h{h}" for blk in at["blocks"] for h in range(heads)]
        x = np.arange(len(names))
        for off, k, colour in ((-0.2, "3x3", "#5a9e6f"), (0.2, "cell", "#4a72b0")):
            rel = np.ravel(at[f"mass_{k}"]) / at[f"uniform_{k}"]
            ax.bar(x + off, rel, 0.4, color=colour, label=f"{k} mass")
        ax.axhline(1.0, color="k", ls="--", lw=0.8)
        ents = ", ".join(f"{e / at['entropy_max']:.2f}" for e in np.ravel(at["entropy"]))
        ax.set_xticks(x, names, fontsize=7)
        ax.set_xlabel(f"block / head (entropy / ln P: {ents})", fontsize=7)
        ax.legend(frameon=False, fontsize=7)
    ax.set_ylabel("attention mass / uniform")
    ax.set_title(f"overhead attention on the target (step {at['step']})", fontsize=9)
    for a in axes:
        a.spines[["top", "right"]].set_visible(False)
    return save_figure(fig, path)


def plot_attention(diag: Mapping[str, Any], frames: Mapping[str, Any], prefix: str) -> list[str]:
    """<prefix>_attention_step<STEP>.png (prefix: a path without extension, the JSON's; several runs'
    diagnostics share a results folder) for every checkpoint of diag["pictures"] (diagnose's); returns
    the paths and records in each checkpoint's entry its png (this path) and layout (pixel rows / columns
    of every panel's top-left corner: rows per frame, columns per block x view, block-major).

    Rows: the frames; columns: each grafted block's views (overhead, left wrist, right wrist). A panel is
    the view's RGB (frames["rgb"], PICTURE_SCALE pixels per pixel) blended with PICTURE_ALPHA of
    PICTURE_CMAP(attention x P / colour_max) on the nearest-upsampled grid, colour_max the largest
    attention / uniform of every checkpoint's maps (one scale, so the pictures compare over training);
    the overhead panel outlines the target's 3x3 cells in white. The pixels are placed unresampled
    (figimage), so a panel's pixel is the blend of its map's cell.
    """
    try:
        import matplotlib
    except ImportError:
        print("plot_attention: matplotlib is not installed (a dev dependency); skipped", prefix)
        return []
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: optional dependency

    pic = diag["pictures"]
    idx, views, blocks = pic["frames"], pic["views"], pic["blocks"]
    (gh, gw), cmap = pic["grid_hw"], matplotlib.colormaps[PICTURE_CMAP]
    rgb = np.asarray(frames["rgb"])[idx]  # [F V h w 3] uint8
    h, w, s = rgb.shape[2], rgb.shape[3], PICTURE_SCALE
    ph, pw, gap, group_gap = h * s, w * s, 4, 14
    nv, ncol = len(views), len(blocks) * len(views)
    top, left, bottom, right = 52, 112, 44, 12
    rows = [top + f * (ph + gap) for f in range(len(idx))]
    cols = [left + j * (pw + gap) + (j // nv) * group_gap for j in range(ncol)]
    H, W = rows[-1] + ph + bottom, cols[-1] + pw + right
    vmax = max(float(np.max(c["maps"])) for c in pic["checkpoints"]) * gh * gw
    pic["colour_max"] = vmax
    paths = []
    for ck in pic["checkpoints"]:
        maps = np.asarray(ck["maps"], np.float64)  # [F M V gh gw] (its JSON keeps them in maps_beside's npz)
        canvas = np.ones((H, W, 3))
        for f in range(len(idx)):
            for m in range(len(blocks)):
                for v in range(nv):
                    cell = pic["cells"][f] if v == 0 else -1
                    panel = attention_overlay(rgb[f, v], maps[f, m, v], vmax, cell, cmap)
                    canvas[rows[f]:rows[f] + ph, cols[m * nv + v]:cols[m * nv + v] + pw] = panel
        bar_w = min(240, W - left - right)
        canvas[H - 30:H - 18, left:left + bar_w] = cmap(np.linspace(0, 1, bar_w))[None, :, :3]
        img = np.floor(canvas * 255 + 0.5).astype(np.uint8)
        fig = plt.figure(figsize=(W / 100, H / 100), dpi=100)
        fig.figimage(img, 0, 0, origin="upper")

        def text(x, y, t, fig=fig, **kw):  # at pixel (x, y) from the top left
            fig.text(x / W, 1 - y / H, t, **({"fontsize": 7} | kw))

        name = os.path.basename(os.path.normpath(diag.get("run_dir", "")))
        text(6, 4, f"{name} step {ck['step']}: attention over each view's {gh}x{gw} grid\nmean over heads, "
             f"action tokens and {diag.get('num_steps')} Euler steps; white box: the target's 3x3 cells",
             va="top", fontsize=8)
        for j in range(ncol):
            text(cols[j] + pw / 2, top - 4, f"block {blocks[j // nv]}: {views[j % nv]}", ha="center",
                 va="bottom")
        for f in range(len(idx)):
            text(6, rows[f] + ph / 2, f"{pic['task'][f]}\n{pic['config'][f]}\nseed {pic['seed'][f]}",
                 va="center")
        text(left + bar_w + 8, H - 24, f"attention / uniform (1/{gh * gw}): 0 to {vmax:.2f}", va="center")
        path = f"{prefix}_attention_step{ck['step']}.png"
        save_figure(fig, path, dpi=100, tight=False)  # the layout below is in these pixels
        ck["png"], ck["layout"] = path, {"rows": rows, "cols": cols, "panel_hw": [ph, pw], "size_hw": [H, W]}
        paths.append(path)
    return paths


def maps_beside(diag: dict[str, Any], path: str) -> dict[str, Any]:
    """diag as its JSON at path holds it: the pictures' maps go to <path name>_pictures.npz beside it
    (float16, compressed: a fifteenth of the lists' JSON bytes, which had made the committed results too
    large for the GPU machine's 64 MiB carry), each checkpoint naming its array (maps_key)."""
    if "pictures" not in diag:
        return diag
    npz = os.path.splitext(path)[0] + "_pictures.npz"
    cks = diag["pictures"]["checkpoints"]
    with atomic_open(npz, "wb") as f:
        np.savez_compressed(f, **{f"step_{c['step']}": np.asarray(c["maps"], np.float16) for c in cks})
    kept = [{**{k: v for k, v in c.items() if k != "maps"}, "maps_key": f"step_{c['step']}"} for c in cks]
    return {**diag, "pictures": {**diag["pictures"], "maps_file": os.path.basename(npz), "checkpoints": kept}}


def picture_maps(path: str) -> dict[int, np.ndarray]:
    """{step: maps [F M V gh gw] float32} of the diagnostics JSON at path (maps_beside's npz)."""
    with open(path) as f:
        pic = json.load(f)["pictures"]
    with np.load(os.path.join(os.path.dirname(path), pic["maps_file"])) as z:
        return {c["step"]: z[c["maps_key"]].astype(np.float32) for c in pic["checkpoints"]}


# ----------------------------------------------------------------------------- helpers
def _pictures(frames, steps, per, blocks, grid_hw, image_hw, n) -> dict[str, Any]:
    """diag["pictures"]: the picture frames and, per checkpoint, the maps [F M V gh gw] (5 significant
    digits) of measure's view_attention; plot_attention adds each PNG's path and layout."""
    idx = picture_frames(len(frames["rel"]), n)
    cells = target_cells(frames["target"][idx], frames["K"][idx, 0], frames["T_cam_to_world"][idx, 0],
                         grid_hw, image_hw)["cell"]
    nv = per[-1]["view_attention"].shape[2]
    views = [VIEW_NAMES[v] if v < len(VIEW_NAMES) else f"view{v}" for v in range(nv)]
    shape = (len(idx), len(blocks), nv, *grid_hw)
    sig = lambda x: np.array([float(f"{v:.5g}") for v in np.ravel(x)]).reshape(shape).tolist()  # noqa: E731
    return {"frames": idx, "task": [frames["task"][i] for i in idx],
            "config": [frames["config"][i] for i in idx], "seed": [int(frames["seed"][i]) for i in idx],
            "cells": [int(c) for c in cells], "views": views, "blocks": blocks, "grid_hw": list(grid_hw),
            "note": "maps [frame][block][view][row][col]: graft.view_attention, mean over heads, action "
                    "tokens and Euler steps; cells: the target's primary-view cell (-1: out of view)",
            "checkpoints": [{"step": st, "png": None, "maps": sig(p["view_attention"][idx])}
                            for st, p in zip(steps, per, strict=True)]}


def _ridge(X: np.ndarray, Y: np.ndarray, alphas: Sequence[float]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(W [f k], b [k]) per alpha: one SVD of the standardised X serves every alpha."""
    mu, sd = X.mean(0), X.std(0)
    sd = np.where(sd > 0, sd, 1.0)  # a constant feature gets no weight either way
    ym = Y.mean(0)
    U, s, Vt = np.linalg.svd((X - mu) / sd, full_matrices=False)
    UtY = U.T @ (Y - ym)
    out = []
    for a in alphas:
        W = (Vt.T * (s / (s**2 + a * len(X)))) @ UtY / sd[:, None]
        out.append((W, ym - mu @ W))
    return out


def _public(probe: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in probe.items() if k not in ("coef", "intercept")}


def _concat(xs: list) -> Any:
    return sum(xs, []) if isinstance(xs[0], list) else np.concatenate(xs)


@dataclasses.dataclass(frozen=True)
class DiagArgs:
    run_dir: str  # a benchmarks.run.train graft run (holds checkpoints/)
    seeds: str = VALIDATION_SEEDS  # "START:COUNT" per task and config; never the test seeds
    tasks: tuple[str, ...] | None = None  # None: the run's training tasks
    configs: tuple[str, ...] | None = None  # None: the run's training configs
    num_steps: int | None = None  # Euler steps; None: the host's default
    batch_size: int = 32
    seed: int = 0  # split of the probe and the sampler's noise
    out: str | None = None  # JSON path (PNG beside it); default benchmarks/results/<run>/diagnostics.json
    pictures: int = 4  # frames in each <out>_attention_step<STEP>.png (one per kept checkpoint); 0: none


def run(
    run_dir: str,
    out: str | None = None,
    *,
    tasks: Sequence[str] | None = None,
    configs: Sequence[str] | None = None,
    seeds: str = VALIDATION_SEEDS,
    num_steps: int | None = None,
    batch_size: int = 32,
    seed: int = 0,
    pictures: int = 4,
    command: str | None = None,
) -> dict[str, Any]:
    """Render the frames, diagnose run_dir, write out (JSON), the PNG beside it and (pictures > 0) one
    <out name>_attention_step<STEP>.png per kept checkpoint beside it; returns the record.

    tasks/configs None: the run's training tasks and configs; out None: benchmarks/results/<run>/."""
    meta = CheckpointManager(os.path.join(run_dir, "checkpoints")).read_meta()
    data = meta["config"]["data"]
    tasks, configs = tuple(tasks or data["tasks"]), tuple(configs or data["configs"])
    frames = probe_frames(tasks, configs, seeds, tuple(meta["host_config"]["image_hw"]))
    diag = diagnose(run_dir, frames, num_steps=num_steps, batch_size=batch_size, seed=seed, pictures=pictures)
    name = os.path.basename(os.path.normpath(run_dir))
    path = out or os.path.join(ROOT, "benchmarks", "results", name, "diagnostics.json")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    diag["plot"] = os.path.relpath(plot(diag, os.path.splitext(path)[0] + ".png"), ROOT)  # no machine path
    if "pictures" in diag:
        plot_attention(diag, frames, os.path.splitext(os.path.abspath(path))[0])
        for ck in diag["pictures"]["checkpoints"]:
            ck["png"] = ck["png"] and os.path.relpath(ck["png"], ROOT)
    diag |= {"command": command or f"benchmarks.analysis.diagnostics.run({run_dir!r})",
             "device": str(jax.devices()[0]), "date": datetime.datetime.now().isoformat(timespec="seconds"),
             "seeds": seeds, "tasks": list(tasks), "configs": list(configs),
             "checkpoint": fingerprint(meta)}
    write_json(path, maps_beside(diag, path))
    ro, at = diag["readout"], diag["attention"]
    print(f"readout R2 of target - EE: bank {ro['bank']['r2']:.3f}, prefix_out {ro['prefix_out']['r2']:.3f}, "
          f"prefix_embed {ro['prefix_embed']['r2']:.3f}")
    print(f"||delta||/||H|| per block {diag['blocks']}: {diag['delta_ratio']['ratio']}")
    print(f"attention (step {at['step']}): 3x3 mass {at['mass_3x3']} vs uniform {at['uniform_3x3']}, "
          f"entropy {at['entropy']} vs ln P {at['entropy_max']:.3f}")
    dis = at["distractors"]
    if dis["frames"]:
        print(f"target vs distractors on {dis['frames']} frames, per block: 3x3 mass target "
              f"{np.round(dis['mass_3x3_target'], 3).tolist()} vs one distractor "
              f"{np.round(dis['mass_3x3_per_distractor'], 3).tolist()}; target first "
              f"{np.round(dis['target_first'], 2).tolist()} (chance {dis['chance_first']:.2f})")
    for ck in diag.get("pictures", {}).get("checkpoints", []):
        print(f"attention picture (step {ck['step']}): {ck['png']}")
    print(f"wrote {path}")
    return diag


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    a = tyro.cli(DiagArgs, args=argv)
    command = "python -m benchmarks.analysis.diagnostics " + " ".join(sys.argv[1:] if argv is None else argv)
    return run(a.run_dir, a.out, tasks=a.tasks, configs=a.configs, seeds=a.seeds, num_steps=a.num_steps,
               batch_size=a.batch_size, seed=a.seed, pictures=a.pictures, command=command)


if __name__ == "__main__":
    main()
