"""``python -m hosts --preset NAME (--count | --invariant) [--json]``: any host preset of the registry.

--count: parameter counts (jax.eval_shape, nothing allocated; full sizes such as dit_fastwam and pi05_full
work on a laptop). --invariant: Proposition 1 on the preset's graft with fresh weights
(graft_jax.invariant.check_invariant, strict: zero banks give Delta == 0 bitwise at every grafted block);
exits 1 on a violation. For a trained run of any host: ``python -m graft_jax.invariant --checkpoint RUN``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from typing import Literal

import tyro

import hosts
from graft_jax.graft import init_graft
from graft_jax.invariant import check_invariant


@dataclasses.dataclass(frozen=True)
class HostArgs:
    """Parameter counts or the zero-bank invariant of a host preset."""

    preset: Literal[tuple(sorted(hosts.PRESETS))] = "dit_mini"  # type: ignore[valid-type]
    count: bool = False
    """print parameter counts"""
    invariant: bool = False
    """check Proposition 1 on the preset's graft, fresh weights (grafted presets only)"""
    json: bool = False
    """print JSON instead of a table"""
    seed: int = 0


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(HostArgs, args=argv, prog="python -m hosts", description=__doc__.splitlines()[0])
    if not (args.count or args.invariant):
        raise ValueError("count/invariant: nothing to do: pass --count or --invariant")
    cfg = hosts.get_preset(args.preset)
    report: dict = {"preset": args.preset, "family": hosts.family(cfg).__name__}
    if args.count:
        report["counts"] = hosts.count_params(cfg)
    if args.invariant:
        if cfg.graft is None:
            raise ValueError(f"preset: {args.preset!r} has no graft (a *_base preset); pass a grafted one")
        rep = check_invariant(init_graft(cfg.graft, seed=args.seed), cfg.graft, args.seed)
        report["invariant"] = {"passed": bool(rep.passed), "drift": float(rep.drift),
                               "criterion": rep.criterion, "blocks": list(cfg.grafted_blocks),
                               "bridges": cfg.graft.has_bridges}
        if not args.json:
            print(f"bank-only invariant: fresh params, host preset {args.preset} "
                  f"(blocks {cfg.grafted_blocks})")
            print(rep.table())
    if args.json:
        print(json.dumps(report, indent=2))
    elif args.count:
        for k, v in report["counts"].items():
            print(f"{k:>14s} {v:>15,d}")
    if args.invariant and not report["invariant"]["passed"]:
        sys.exit(1)
    return report


if __name__ == "__main__":
    main()
