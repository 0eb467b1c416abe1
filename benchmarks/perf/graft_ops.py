"""Ops in the compiled graft at pi05 shapes: what a batch-1 GPU call pays in launches (issue 40).

    python -m benchmarks.perf.graft_ops [--one-matmul on] [--time] [--out PATH]

At batch 1 the grafted chunk on an H200 is launch-bound (benchmarks/results/gpu_h200/README.md: the bank
build 19.5x its floor), so the number of kernels a call launches is what to cut. The CPU cannot time a
GPU launch, so this counts, in XLA's compiled HLO (jax.jit(f).lower(...).compile().as_text(), on this
backend), the entry computation's instructions that run as kernels (fusions, dots, custom calls,
copies, ...: everything but parameters, tuples, constants and bitcasts) and the dot ops anywhere in the
module. Calls: `bank_build` = BankBuilder then Graft.bank_kv (taps + geometry -> every block's bank K/V),
`bank_kv` alone, `step` = the M grafted blocks' Delta from cached K/V (the graft's part of one denoising
step), `steps` = 10 such steps in one fori_loop, as the sampler runs them (also counted: the loop body's
kernels and, of those, the data moves XLA left inside it, `loop_body_copies`).
graft_jax.config.preset("pi05") shapes (d 1024, 3 views x 432 cells, 4 taps x 1536, M 6, 50 action
tokens), random weights, bfloat16 and float32, batch 1; the weights are abstract (nothing is allocated)
unless --time, which also runs each call (median ms of --repeats, this CPU). The counts are
this backend's compiler's (on the CPU a proxy of a GPU's: XLA fuses differently there); --one-matmul on
compiles the GPU's Graft.bank_kv path here.
"""

from __future__ import annotations

import dataclasses
import datetime
import platform
import re
import subprocess
import sys
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from flax import nnx

import graft_jax
from benchmarks.data.fileio import write_json
from benchmarks.perf import peaks as P
from graft_jax.config import preset
from graft_jax.geometry import FrameParams
from graft_jax.graft import Graft
from graft_jax.invariant import random_graft

TOKENS = 50
STEPS = 10  # the `steps` call's Euler steps (the sampler's default)
# HLO instructions that launch nothing (layout-only or bookkeeping)
_FREE = {"parameter", "tuple", "get-tuple-element", "constant", "bitcast", "after-all", "partition-id"}
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*[^=]*?\s([a-z][\w\-]*)\(", re.M)  # (name, op)


@dataclasses.dataclass(frozen=True)
class OpsArgs:
    dtypes: tuple[str, ...] = ("bfloat16", "float32")
    batch: int = 1
    time: bool = False
    """also run each call here and record its median ms"""
    repeats: int = 10
    one_matmul: Literal["auto", "on", "off"] = "auto"
    """Graft.bank_kv's path: auto, the backend's (on this CPU the per-module matmuls; a tree before
    issue 40's fusion has only that); on, the GPU's one batched matmul; off, the CPU's"""
    out: str | None = None
    """JSON path (default benchmarks/results/graft_ops_<device>.json)"""


def count_ops(hlo: str) -> dict[str, int]:
    """{'kernels': entry instructions that run, 'fusions', 'dots': dot ops in any computation,
    'custom_calls', 'weight_converts'} of one compiled module's text. weight_converts (counted in kernels
    too): casts of a parameter alone, which the CPU adds before a bfloat16 dot (it has no bfloat16 GEMM;
    a GPU has), so kernels - weight_converts is the nearer proxy of a GPU's count in bfloat16."""
    entry = hlo[hlo.index("ENTRY"):]
    entry = entry[: entry.index("\n}")]
    ops = [op for _, op in _INSTR.findall(entry)]
    params = set(re.findall(r"%([\w.\-]+)\s*=\s*[^=]*?\sparameter\(", entry))
    casts = re.findall(r"%wrapped_convert[\w.]*\s*=\s*\S+\s+fusion\(([^)]*)\)", entry)
    return {
        "kernels": sum(op not in _FREE for op in ops),
        "fusions": ops.count("fusion"),
        "dots": len(re.findall(r"\sdot\(", hlo)),
        "custom_calls": len(re.findall(r"\scustom-call\(", hlo)),
        "weight_converts": sum(all(a.strip().lstrip("%") in params for a in c.split(",")) for c in casts),
    }


def count_loop_body(hlo: str) -> dict[str, int]:
    """{'kernels', 'copies'} of the body of the module's while loop (the first): the instructions that run
    at every iteration, and those of them that only move data (copy / transpose / slice fusions and copies):
    loop-invariant moves XLA left inside the loop."""
    body_name = re.search(r"\swhile\([^\n]*?body=%?([\w.\-]+)", hlo).group(1)
    start = re.search(rf"^%?{re.escape(body_name)}\s", hlo, re.M).start()
    body = hlo[start: hlo.index("\n}", start)]
    run = [(n, op) for n, op in _INSTR.findall(body) if op not in _FREE]
    moves = re.compile(r"copy|transpose|slice")
    return {"kernels": len(run), "copies": sum(bool(moves.search(n)) or op == "copy" for n, op in run)}


def inputs(cfg, b: int, dt) -> dict:
    """Random taps, depth, K, T, frame and host states H of the pi05 shapes (graft_bench's)."""
    rng = np.random.default_rng(0)
    n, p = cfg.num_views, cfg.bank.num_tokens
    gh, gw = cfg.bank.grid_hw
    T = np.broadcast_to(np.eye(4, dtype=np.float32), (b, n, 4, 4)).copy()
    T[..., :3, 3] = rng.uniform(-0.5, 0.5, (b, n, 3))
    K = np.array([[80.0, 0, 47.5], [0, 80.0, 35.5], [0, 0, 1]], np.float32)
    return {
        "taps": tuple(jnp.asarray(rng.standard_normal((b, n, p, c), np.float32), dt)
                      for c in cfg.bank.tap_channels),
        "depth": jnp.asarray(rng.uniform(0.4, 2.0, (b, n, gh, gw)), jnp.float32),
        "K": jnp.asarray(np.broadcast_to(K, (b, n, 3, 3))),
        "T": jnp.asarray(T),
        "frame": FrameParams(centre=jnp.zeros(3), scale=jnp.array(0.5), hand_centres=jnp.zeros((2, 3)),
                             hand_scales=jnp.full((2,), 0.3)),
        "H": jnp.asarray(rng.standard_normal((b, TOKENS, cfg.host_width), np.float32), dt),
    }


def calls(graphdef, cfg, one_matmul: str = "auto") -> dict:
    """name -> fn(state, *args) of the three measured calls."""
    flag = {} if one_matmul == "auto" else {"one_matmul": one_matmul == "on"}

    def bank_build(state, x):
        g = nnx.merge(graphdef, state)
        return g.bank_kv(g.bank(x["taps"], x["depth"], x["K"], x["T"], x["frame"]), **flag)

    def bank_kv(state, banks):
        return nnx.merge(graphdef, state).bank_kv(banks, **flag)

    def step(state, H, kv):
        g = nnx.merge(graphdef, state)
        return [g.delta(i, H, kv) for i in range(cfg.num_blocks)]

    def steps(state, H, kv):  # the sampler's shape: STEPS Euler steps of every block's Delta in one loop
        g = nnx.merge(graphdef, state)

        def body(_, h):
            for i in range(cfg.num_blocks):
                h = h + g.delta(i, h, kv)
            return h

        return jax.lax.fori_loop(0, STEPS, body, H)

    return {"bank_build": bank_build, "bank_kv": bank_kv, "step": step, "steps": steps}


def measure(cfg, dt, b: int, with_time: bool, repeats: int, one_matmul: str = "auto") -> dict:
    make = lambda: Graft(cfg, rngs=nnx.Rngs(0), dtype=dt, param_dtype=dt)  # noqa: E731
    graphdef, abstract = nnx.split(nnx.eval_shape(make))
    x = inputs(cfg, b, dt)
    fns = calls(graphdef, cfg, one_matmul)
    banks = jax.ShapeDtypeStruct((b, cfg.num_views, cfg.bank.num_tokens, cfg.width), dt)
    kv = jax.eval_shape(fns["bank_kv"], abstract, banks)
    args = {"bank_build": (x,), "bank_kv": (banks,), "step": (x["H"], kv), "steps": (x["H"], kv)}
    rows = {}
    for name, fn in fns.items():
        hlo = jax.jit(fn).lower(abstract, *args[name]).compile().as_text()
        rows[name] = count_ops(hlo)
        if name == "steps":
            rows[name].update({f"loop_body_{k}": v for k, v in count_loop_body(hlo).items()})
    if with_time:
        state = nnx.state(random_graft(cfg, 0, std=0.02, dtype=dt))
        real_banks = jax.jit(lambda s, x: nnx.merge(graphdef, s).bank(
            x["taps"], x["depth"], x["K"], x["T"], x["frame"]))(state, x)
        real_kv = jax.jit(fns["bank_kv"])(state, real_banks)
        real = {"bank_build": (x,), "bank_kv": (real_banks,), "step": (x["H"], real_kv),
                "steps": (x["H"], real_kv)}
        for name, fn in fns.items():
            f = jax.jit(fn)
            rows[name]["cpu_median_ms"] = P.median_ms(lambda f=f, a=real[name]: f(state, *a), repeats)
    return rows


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(OpsArgs, args=argv, description=__doc__.splitlines()[0])
    if args.batch < 1:
        raise ValueError(f"batch: expected >= 1, got {args.batch}")
    cfg = preset("pi05")
    dev = jax.devices()[0]
    src = Path(graft_jax.__file__).parent.parent  # the graft library timed (a before/after run may swap it)
    commit = subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True,
                            cwd=src).stdout.strip()
    report = {
        "command": "python -m benchmarks.perf.graft_ops "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "graft_jax": str(src),
        "commit": commit or None,  # None: src is no git checkout
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "versions": {"jax": jax.__version__, "python": platform.python_version()},
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "batch": args.batch,
        "shapes": {"width": cfg.width, "views": cfg.num_views, "bank_tokens": cfg.bank.num_tokens,
                   "taps": list(cfg.bank.tap_channels), "grafted_blocks": cfg.num_blocks,
                   "action_tokens": TOKENS},
        "one_matmul": args.one_matmul,
        "rows": {d: measure(cfg, jnp.dtype(d), args.batch, args.time, args.repeats, args.one_matmul)
                 for d in args.dtypes},
    }
    out = Path(args.out or f"benchmarks/results/graft_ops_{dev.platform}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, report, indent=2)
    for d, rows in report["rows"].items():
        for name, r in rows.items():
            print(f"{d:<9} {name:<11} " + " ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                                                    for k, v in r.items()))
    print(f"wrote {out}")
    return report


if __name__ == "__main__":
    main()
