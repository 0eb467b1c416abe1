"""Where the grafted train step's extra FLOPs go (issue 40 item 3): XLA's FLOP count, piece by piece.

    python -m benchmarks.perf.graft_cost                                  # dit_mini, batch 32, tap_pool 1 2 3
    python -m benchmarks.perf.graft_cost --host dit_tiny --batch 2 --tap-pools 1 2 --no-step   # seconds

No timing, so a loaded machine does not matter: every number is XLA's cost_analysis of a compiled
function (benchmarks.perf.train_step.xla_flops_of), built through train_step's own setup (_setup: the
benchmarks.run.train preset's host, optimizer and batch, on synthetic frames and random taps).

* step: the whole train step of the grafted host and of its *_base, as --vs-base compiles them, but over
  the batch in one pass (microbatches 1: XLA counts a scan's body once, so the preset's 4 slices would
  count a quarter of the batch); added = graft step - base step.
* pieces, forward alone and forward + backward (jax.vjp against a random cotangent, for the inputs the
  step differentiates: the graft's parameters always; the banks for the K/V, the host states H and the
  K/V for delta, since the host and the bank train too):
    bank             hosts.make_banks: the whole bank build from the stop-gradient taps
    bank.appearance  BankBuilder.appearance: tap projections (after pooling), norms, W_fuse
    bank.geometry    bank.spatial_vector + the geometry MLP s = MLP(u)
    bank.film_out    bank - appearance - geometry: FiLM, W_out, out_norm, embeddings, centring
    bank_kv          graft.bank_kv: N(B), W_K, W_V (+ key norm) of every grafted block and view
    delta            graft.delta of every grafted block, as often as one train step calls it (the calls
                     counted by tracing the host's training loss): queries, attention, W_O, P_v, the
                     auxiliary views and W_merge
  "other" = added - the pieces' forward + backward: the optimizer on the graft's parameters, kappa, the
  inject adds, and whatever XLA fuses differently in the whole step.
* analytic: the pieces' matmul FLOPs (2 per multiply-add), forward, and forward + backward = 3 x forward
  less the input gradients the step never takes (the taps' projections and geo_in read frozen inputs).

Grids: tap_pool k pools the 18x24 taps k x k onto the bank (policy.pooled_bank: 1 -> 18x24, 2 -> 9x12,
3 -> 6x8). JSON: benchmarks/results/train_step/<host>_graft_flops_b<batch>.json (--out), with the
command, device, versions and date; prints a table.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from types import SimpleNamespace
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

import hosts
from benchmarks import policy
from benchmarks.data.fileio import write_json
from benchmarks.perf.train_step import HOST_PRESETS, _setup, provenance, xla_flops_of
from benchmarks.sim import cpu_compiler_options
from graft_jax.bank import BankBuilder, spatial_dim, spatial_vector
from graft_jax.geometry import resample_depth_nearest
from graft_jax.graft import Graft

GRAFTED = tuple(h for h in HOST_PRESETS if f"{h}_base" in HOST_PRESETS)
PIECES = ("bank", "bank.appearance", "bank.geometry", "bank.film_out", "bank_kv", "delta")
ADDED_PIECES = ("bank", "bank_kv", "delta")  # disjoint: their sum is the part of `added` they explain


def analytic_flops(cfg, batch: int, delta_calls: int) -> dict[str, dict[str, float]]:
    """Matmul FLOPs of each piece at this batch: {"fwd", "fwd_bwd"} per piece (2 per multiply-add).

    T = batch x views x P bank tokens; the appearance and geometry MLP's first layers read frozen inputs
    (the taps, u), so their backward is the weight gradient alone; every other matmul's backward is 2x its
    forward. delta: q = batch x horizon action tokens per call, views V:
    2 q d^2 (V [W_Q] + (V-1) [P_v] + V [W_O] + (V-1) [W_merge]) + 2 x 2 q P d V [logits, probs.V]
    (+ 2 x 2 q host d through bridges)."""
    g = cfg.graft
    b = g.bank
    d, V, P, L, M = g.width, b.num_views, b.num_tokens, len(b.tap_channels), g.num_blocks
    h = b.geometry_hidden or d
    T = batch * V * P
    taps = 2 * T * sum(b.tap_channels) * d
    geo_in = 2 * T * spatial_dim(b) * h
    parts = {
        "bank.appearance": (taps + 2 * T * L * d * d, taps),
        "bank.geometry": (geo_in + 2 * T * h * d, geo_in),
        "bank.film_out": (2 * T * (2 * d * d + 2 * d * d), 0),  # Gamma, beta (d x d); W_out (2d x d)
        "bank_kv": (M * 2 * 2 * T * d * d, 0),
    }
    q = batch * cfg.horizon
    per_call = 2 * q * d * d * (4 * V - 2) + 4 * q * P * d * V
    if g.has_bridges:
        per_call += 4 * q * g.host_width * d
    parts["delta"] = (delta_calls * per_call, 0)
    out = {k: {"fwd": float(f), "fwd_bwd": float(3 * f - frozen)} for k, (f, frozen) in parts.items()}
    out["bank"] = {k: sum(out[p][k] for p in ("bank.appearance", "bank.geometry", "bank.film_out"))
                   for k in ("fwd", "fwd_bwd")}
    return out


@contextlib.contextmanager
def _counting(counts: dict[str, int]):
    """Count the calls of the graft's pieces while a function is traced (the host's own call pattern)."""
    originals = {"bank": BankBuilder.__call__, "bank_kv": Graft.bank_kv, "delta": Graft.delta}
    owners = {"bank": BankBuilder, "bank_kv": Graft, "delta": Graft}
    attr = {"bank": "__call__", "bank_kv": "bank_kv", "delta": "delta"}

    def wrap(name):
        def counted(*a, **k):
            counts[name] = counts.get(name, 0) + 1
            return originals[name](*a, **k)
        return counted

    try:
        for name in originals:
            setattr(owners[name], attr[name], wrap(name))
        yield counts
    finally:
        for name, fn in originals.items():
            setattr(owners[name], attr[name], fn)


def _compile_flops(fn, *args) -> float:
    return xla_flops_of(jax.jit(fn, compiler_options=cpu_compiler_options()).lower(*args).compile())


def _fwd_and_vjp(fn, params, diff: tuple, fixed: tuple, key) -> dict[str, float]:
    """XLA FLOPs of fn(params, *diff, *fixed) forward, and forward + its VJP w.r.t. (params, *diff)."""
    out = jax.eval_shape(fn, params, *diff, *fixed)
    leaves, tree = jax.tree.flatten(out)
    keys = jax.random.split(key, len(leaves))
    ct = jax.tree.unflatten(tree, [jax.random.normal(k, x.shape, x.dtype)
                                   for k, x in zip(keys, leaves, strict=True)])

    def fwd_bwd(p, dif, fix, cot):  # the output too, as value_and_grad: else XLA drops a last linear map
        out, vjp = jax.vjp(lambda p_, *d_: fn(p_, *d_, *fix), p, *dif)
        return out, vjp(cot)

    return {"fwd": _compile_flops(fn, params, *diff, *fixed),
            "fwd_bwd": _compile_flops(fwd_bwd, params, diff, fixed, ct)}


def piece_fns(s: SimpleNamespace) -> tuple[dict[str, tuple], dict[str, int]]:
    """The pieces of train_step._setup's grafted host s, each as (fn, diff, fixed): fn(graft params, *diff,
    *fixed), the step differentiating (graft params, *diff); and the calls of bank, bank_kv and delta in one
    trace of the host's training loss (delta: one per grafted block per flow-matching forward)."""
    cfg, params, batch = s.cfg, s.state.params, s.batch
    batch_ = jax.device_put(s.host_batch(0))
    obs = batch_[0]

    def model_with(gp):
        return policy.merge(s.graphdef, {**params, "graft": gp})

    counts: dict[str, int] = {}
    with _counting(counts):  # the host's training call pattern, traced only
        jax.eval_shape(lambda p: hosts.loss_fn(model_with(p), batch_, jax.random.PRNGKey(0), train=True),
                       params["graft"])
    bcfg = cfg.graft.bank  # depth on the bank's grid, as make_banks resamples it
    depth = obs.depth if obs.depth.shape[-2:] == bcfg.grid_hw else resample_depth_nearest(obs.depth,
                                                                                           bcfg.grid_hw)
    taps = tuple(jax.lax.stop_gradient(t) for t in obs.taps)

    def bank(gp, o):
        return hosts.make_banks(model_with(gp), o)

    def appearance(gp, t):
        return model_with(gp).graft.bank.appearance(t)

    def geometry(gp, dep, o):
        m = model_with(gp)
        bb = m.graft.bank
        u = spatial_vector(dep, o.K, o.T_cam_to_world, m.frame(), bb.cfg, tuple(o.wrist_view_ids))
        return bb.geo_out(jax.nn.gelu(bb.geo_in(u.astype(bb.dtype))))  # as BankBuilder.__call__

    def kv_of(gp, banks, o):
        return hosts.bank_kv(model_with(gp), o, banks)

    blocks = cfg.graft.num_blocks

    def deltas(gp, Hs, kv):  # every call of one train step, block i on call i mod M
        g = model_with(gp).graft
        return [g.delta(j % blocks, H, kv) for j, H in enumerate(Hs)]

    banks = jax.eval_shape(bank, params["graft"], obs)
    banks = jnp.asarray(np.random.default_rng(0).standard_normal(banks.shape), banks.dtype)
    kv = jax.jit(kv_of)(params["graft"], banks, obs)
    rng = np.random.default_rng(1)
    Hs = tuple(jnp.asarray(rng.standard_normal((batch, cfg.horizon, cfg.graft.host_width)), s.dtype)
               for _ in range(counts["delta"]))
    fns = {"bank": (bank, (), (obs,)), "bank.appearance": (appearance, (), (taps,)),
           "bank.geometry": (geometry, (), (depth, obs)), "bank_kv": (kv_of, (banks,), (obs,)),
           "delta": (deltas, (Hs, kv), ())}
    return fns, counts


def piece_flops(s: SimpleNamespace, names: tuple[str, ...] = PIECES) -> tuple[dict, dict[str, int]]:
    """({piece: {"fwd", "fwd_bwd"}} XLA FLOPs of the named pieces, the calls per train step);
    bank.film_out (bank - appearance - geometry) needs those three."""
    fns, counts = piece_fns(s)
    gp, key = s.state.params["graft"], jax.random.PRNGKey(0)
    xla = {}
    for i, name in enumerate(n for n in names if n in fns):
        fn, diff, fixed = fns[name]
        xla[name] = _fwd_and_vjp(fn, gp, diff, fixed, jax.random.fold_in(key, i))
    if "bank.film_out" in names:
        xla["bank.film_out"] = {k: xla["bank"][k] - xla["bank.appearance"][k] - xla["bank.geometry"][k]
                                for k in ("fwd", "fwd_bwd")}
    return xla, counts


def grid_breakdown(host: str, batch: int, tap_pool: int, with_step: bool = True,
                   base_flops: float | None = None) -> dict:
    """One grid's record: the pieces' XLA and analytic FLOPs, the delta calls per train step and, with
    with_step, the whole steps' (base_flops: the base step's count, if already compiled) and fractions."""
    s = _setup(host, batch, 1, batch, tap_pool)
    cfg, bcfg = s.cfg, s.cfg.graft.bank
    xla, counts = piece_flops(s)
    n_delta, blocks = counts["delta"], cfg.graft.num_blocks
    ana = analytic_flops(cfg, batch, n_delta)
    rec = {
        "tap_pool": bcfg.tap_pool, "grid_hw": list(bcfg.grid_hw), "tap_grid_hw": list(bcfg.tap_grid_hw),
        "bank_tokens": batch * bcfg.num_views * bcfg.num_tokens, "calls_per_train_step": counts,
        "delta_calls_per_sample_actions": blocks * cfg.num_steps,  # bank and bank_kv once per observation
        "pieces": {p: {"xla_fwd": xla[p]["fwd"], "xla_fwd_bwd": xla[p]["fwd_bwd"],
                       "analytic_fwd": ana[p]["fwd"], "analytic_fwd_bwd": ana[p]["fwd_bwd"]} for p in PIECES},
    }
    if with_step:
        step = _compile_flops(s.train_step, s.state, s.host_batch(0))
        if base_flops is None:
            base = _setup(f"{host}_base", batch, 1, batch)
            base_flops = _compile_flops(base.train_step, base.state, base.host_batch(0))
        added = step - base_flops
        explained = sum(xla[p]["fwd_bwd"] for p in ADDED_PIECES)
        rec.update(step_flops_xla=step, base_step_flops_xla=base_flops, added_flops_xla=added,
                   flops_xla_graft_over_base=step / base_flops, other_flops_xla=added - explained)
        for p in PIECES:
            rec["pieces"][p]["fraction_of_added"] = xla[p]["fwd_bwd"] / added
        rec["other_fraction_of_added"] = (added - explained) / added
    return rec


def run(host: str, batch: int, tap_pools: tuple[int, ...], with_step: bool = True) -> dict:
    grids, base = [], None
    for k in tap_pools:
        grids.append(grid_breakdown(host, batch, k, with_step, base))
        base = grids[-1].get("base_step_flops_xla")  # the base has no bank: one compile for every grid
    return {**provenance("benchmarks.perf.graft_cost"), "host": host, "base_host": f"{host}_base",
            "train_preset": HOST_PRESETS[host], "batch": batch, "microbatches": 1, "grids": grids}


def format_table(rec: dict) -> str:
    g = 1e9
    lines = [f"{rec['host']} batch {rec['batch']}: GFLOP (XLA fwd / fwd+bwd, analytic matmul fwd+bwd), "
             "share of the graft's added FLOPs"]
    for r in rec["grids"]:
        gh, gw = r["grid_hw"]
        head = f"grid {gh}x{gw} (tap_pool {r['tap_pool']}, {r['bank_tokens']} bank tokens)"
        if "step_flops_xla" in r:
            head += (f": step {r['step_flops_xla'] / g:.2f}, base {r['base_step_flops_xla'] / g:.2f}, "
                     f"added {r['added_flops_xla'] / g:.2f} ({r['flops_xla_graft_over_base']:.2f}x base)")
        lines += [head, f"  {'piece':16} {'fwd':>8} {'fwd+bwd':>8} {'analytic':>8} {'of added':>8}"]
        for p, v in r["pieces"].items():
            frac = f"{v['fraction_of_added']:8.1%}" if "fraction_of_added" in v else f"{'':8}"
            lines.append(f"  {p:16} {v['xla_fwd'] / g:8.2f} {v['xla_fwd_bwd'] / g:8.2f} "
                         f"{v['analytic_fwd_bwd'] / g:8.2f} {frac}")
        if "other_flops_xla" in r:
            lines.append(f"  {'other':16} {'':8} {r['other_flops_xla'] / g:8.2f} {'':8} "
                         f"{r['other_fraction_of_added']:8.1%}")
    return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class CostArgs:
    host: Literal[GRAFTED] = "dit_mini"  # type: ignore[valid-type]
    batch: int = 32
    tap_pools: tuple[int, ...] = (1, 2, 3)
    """the bank's tap_pool per grid (18x24 taps: 1 -> 18x24, 2 -> 9x12, 3 -> 6x8)"""
    step: bool = True
    """also compile the whole graft and base train steps (added FLOPs, fractions); --no-step: pieces only"""
    out: str | None = None


def main(argv: list[str] | None = None) -> dict:
    a = tyro.cli(CostArgs, args=argv, description=__doc__.splitlines()[0])
    rec = run(a.host, a.batch, a.tap_pools, a.step)
    name = f"{a.host}_graft_flops_b{a.batch}.json"
    path = a.out or os.path.join("benchmarks", "results", "train_step", name)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_json(path, rec)
    print(format_table(rec))
    print(f"wrote {path}")
    return rec


if __name__ == "__main__":
    main()
