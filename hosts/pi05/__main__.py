"""``python -m hosts.pi05 --preset NAME --count [--json]``: parameter counts of a host preset (eval_shape).

pi05_full against openpi's pi0.5: the expert is openpi's Gemma-300M expert with adaRMS, 427,932,672
parameters exactly; the trunk is Gemma-2B with openpi's 257152 x 2048 embedding table. The host total
differs from openpi's ~3.35B only through the image encoder, a plain ViT of So400m's sizes (width 1152,
depth 27, mlp 4304, patch 14, 224x224) plus a 1152->2048 projection, standing in for SigLIP.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Literal

import tyro

from hosts.pi05.config import PRESETS, get_preset
from hosts.pi05.model import OPENPI_EXPERT, OPENPI_TOTAL, count_params


@dataclasses.dataclass(frozen=True)
class CountArgs:
    """Parameter counts of a host preset (eval_shape)."""

    preset: Literal[tuple(sorted(PRESETS))] = "pi05_mini"  # type: ignore[valid-type]
    count: bool = False
    """print parameter counts (the only action)"""
    json: bool = False
    """print JSON instead of a table"""


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(CountArgs, args=argv, prog="python -m hosts.pi05", description=__doc__.splitlines()[0])
    if not args.count:
        raise ValueError("count: nothing to do: pass --count")
    counts = count_params(get_preset(args.preset))
    report = {
        "preset": args.preset,
        **counts,
        "openpi": {"expert": OPENPI_EXPERT, "total": OPENPI_TOTAL},
        "expert_vs_openpi": counts["expert"] / OPENPI_EXPERT,
        "host_vs_openpi": counts["host"] / OPENPI_TOTAL,
        "graft_fraction_of_host": counts["graft"] / counts["host"],
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for k in ("expert", "heads", "trunk", "embedding", "image_encoder", "host", "graft", "lora", "total"):
            print(f"{k:>14s} {counts[k]:>15,d}")
        print(f"{'host/openpi':>14s} {report['host_vs_openpi']:>15.4f}  (openpi ~{OPENPI_TOTAL / 1e9:.2f}B)")
    return report


if __name__ == "__main__":
    main()
