"""Table param-cost reproduced: trainable parameters of the graft, counted by building the modules.

`python -m graft_jax.cost [--json] [--mode strict|paper]` builds every preset of Table param-cost under
`nnx.eval_shape` (shapes only, nothing allocated) and prints our counts beside the paper's.

Columns. injection = the projection matrices W_Q, W_K, W_V, W_O of the N per-view cross-attentions, the
N-1 query projections P_v and the merge W_merge: exactly M (6N-2) d^2 (Eq. param-count). Our design also
adds, per cross-attention, the query LayerNorm (scale + bias, 2d), the K/V norm scale (d), the per-head
q/k RMS-norm scales (2 d/heads) and one logit gain per head; `paper` mode adds zero-initialised biases
(K/V LayerNorm, W_K, W_V of every view, primary W_O). These are reported separately as "norms".

Why our bank builder is not the paper's 46.0M. Ours (graft_jax.bank.BankBuilder) holds: per-tap projections
P_l (sum_l c_l d = 6.3M for 4 x 1536), per-tap gains and layer embeddings, the fusion W_fuse (4 d^2 = 4.2M),
a two-layer geometry MLP u -> d -> d (the input u has only 3(2B+1)(1+E)+4 = 193 channels), FiLM Gamma and
beta (2 d^2), W_out (2 d^2), the output LayerNorm and the grid (P d) and view embeddings: 16.4M at pi05. The
paper does not list its builder's layers; 46.0M is ~30M more, i.e. about 28 extra d x d matrices (e.g. a
wider or deeper geometry MLP, or per-tap MLPs). What both agree on, and what the tests pin, is the only
backbone-dependent term: the tap projections, so VGGT-Omega (4 x 2048) minus DA3 (4 x 1536) is
4 * 512 * 1024 = 2.1M in both (paper: 48.1M - 46.0M).

Rounding. M (6N-2) d^2 is 100.66M for M = 6 (paper 100.7M) and 167.77M for M = 10; the paper's 168.0M is
10 x 16.8M, its per-block figure rounded before multiplying. Bridges: 10 * 2 * 3072 * 1024 = 62.9M.
Must not import hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Literal

import jax
from flax import nnx

from graft_jax.config import PRESETS, GraftConfig, preset
from graft_jax.graft import Graft

# Table param-cost of the paper, in millions: (grafted blocks, bank builder, injection, bridges, total)
PAPER_TABLE: dict[str, tuple[int, float, float, float, float]] = {
    "pi05": (6, 46.0, 100.7, 0.0, 146.8),
    "xvla": (6, 46.0, 100.7, 0.0, 146.8),
    "pi05_vggt": (6, 48.1, 100.7, 0.0, 148.9),
    "fastwam": (10, 46.0, 168.0, 0.0, 214.0),
    "lingbotva": (10, 46.0, 168.0, 62.9, 276.9),
}
_MATRICES = {"w_q", "w_k", "w_v", "w_o", "proj", "w_merge"}
_BRIDGES = {"bridge_down", "bridge_up"}


@dataclasses.dataclass(frozen=True)
class ParamCount:
    """Trainable parameter counts of one graft configuration (exact integers)."""

    blocks: int
    bank: int
    injection: int  # projection matrices only: M (6N-2) d^2
    norms: int  # norms, logit gains and (paper mode) biases of the injection blocks
    bridges: int

    @property
    def total(self) -> int:
        return self.bank + self.injection + self.norms + self.bridges


def injection_formula(num_blocks: int, num_views: int, width: int) -> int:
    """Eq. param-count: M (6N - 2) d^2."""
    return num_blocks * (6 * num_views - 2) * width * width


def bridge_formula(num_blocks: int, host_width: int, width: int) -> int:
    """Bias-free down and up projections per grafted block: M * 2 * host_width * d (0 without bridges)."""
    return num_blocks * 2 * host_width * width if host_width > width else 0


def count_params(cfg: GraftConfig) -> ParamCount:
    """Count by building Graft(cfg) under nnx.eval_shape: nothing is allocated, any size works on a laptop."""
    abstract = nnx.eval_shape(lambda: Graft(cfg, rngs=nnx.Rngs(0)))
    totals = {"bank": 0, "injection": 0, "norms": 0, "bridges": 0}
    for path, leaf in jax.tree_util.tree_leaves_with_path(nnx.state(abstract, nnx.Param)):
        keys = [getattr(p, "key", getattr(p, "name", getattr(p, "idx", None))) for p in path]
        n = math.prod(leaf.shape)
        if keys[0] == "bank":
            totals["bank"] += n
        elif keys[0] != "blocks":
            raise ValueError(f"unexpected top-level parameter {keys}")
        elif _BRIDGES.intersection(keys):
            totals["bridges"] += n
        elif _MATRICES.intersection(keys):
            totals["injection"] += n
        else:
            totals["norms"] += n
    return ParamCount(blocks=cfg.num_blocks, **totals)


def cost_table(names=tuple(PAPER_TABLE), **overrides) -> list[dict]:
    """One row per preset: our exact counts and the paper's figures (millions)."""
    rows = []
    for name in names:
        cfg = preset(name, **overrides)
        c = count_params(cfg)
        p = PAPER_TABLE.get(name)
        rows.append(
            dict(
                preset=name,
                mode=cfg.mode,
                blocks=c.blocks,
                bank=c.bank,
                injection=c.injection,
                norms=c.norms,
                bridges=c.bridges,
                total=c.total,
                injection_formula=injection_formula(cfg.num_blocks, cfg.num_views, cfg.width),
                paper=None
                if p is None
                else dict(zip(("blocks", "bank", "injection", "bridges", "total"), p, strict=True)),
            )
        )
    return rows


def format_table(rows: list[dict]) -> str:
    m = lambda n: f"{n / 1e6:.1f}M"  # noqa: E731
    pm = lambda r, k: "--" if r["paper"] is None else (f"{r['paper'][k]:.1f}M" if r["paper"][k] else "--")  # noqa: E731
    head = (
        f"{'preset':<10} {'blocks':>6}  {'bank ours/paper':>16}  {'injection ours/paper':>20}  "
        f"{'norms':>6}  {'bridges ours/paper':>18}  {'total ours/paper':>17}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        br = m(r["bridges"]) if r["bridges"] else "--"
        lines.append(
            f"{r['preset']:<10} {r['blocks']:>6}  {m(r['bank']) + ' / ' + pm(r, 'bank'):>16}  "
            f"{m(r['injection']) + ' / ' + pm(r, 'injection'):>20}  {r['norms'] / 1e6:>5.2f}M  "
            f"{br + ' / ' + pm(r, 'bridges'):>18}  {m(r['total']) + ' / ' + pm(r, 'total'):>17}"
        )
    by = {r["preset"]: r for r in rows}
    if "pi05" in by and "pi05_vggt" in by:
        lines.append(
            f"VGGT - DA3 bank builder: {(by['pi05_vggt']['bank'] - by['pi05']['bank']) / 1e6:.1f}M "
            "(paper 48.1M - 46.0M = 2.1M)"
        )
    ok = all(r["injection"] == r["injection_formula"] for r in rows)
    lines.append(f"injection == M(6N-2)d^2 for every preset: {ok}")
    return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class CostArgs:
    """Parameter cost of the graft (paper Table param-cost)."""

    json: bool = False
    """print JSON instead of the table"""
    mode: Literal["strict", "paper"] = "strict"
    preset: tuple[Literal[tuple(sorted(PRESETS))], ...] = ()  # type: ignore[valid-type]
    """one or more presets; default: the table"""


def main(argv=None) -> int:
    import tyro  # the CLI's parser (the [bench] extra); cost_table needs only the core install

    args = tyro.cli(CostArgs, args=argv, description=__doc__.split("\n")[0])
    rows = cost_table(tuple(args.preset or PAPER_TABLE), mode=args.mode)
    print(json.dumps(rows, indent=2) if args.json else format_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
