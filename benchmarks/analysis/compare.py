"""Two evaluations of the same seeds, episode by episode: which run ends closer to the goal, and by how much.

    python -m benchmarks.analysis.compare runs/a/eval.json runs/b/eval.json \
        --out benchmarks/results/x/a_vs_b.json

Each file is a `benchmarks.run.evaluate --out` JSON (or an experiment's eval_<mode>.json). Per config both
hold: success of each, Task.goal_error (cm) of each (mean ± SE, median), and the paired difference a - b
over the same (task, seed) episodes (mean ± SE of the per-episode difference, and in how many a is closer),
the comparison the results READMEs report between training runs.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from typing import Any

import tyro

from benchmarks.analysis.report import CONFIGS, episode_values, mean_se_median, paired_difference
from benchmarks.data.fileio import write_json


def compare(a: dict, b: dict) -> dict[str, Any]:
    """{config: {"a", "b": goal error and successes, "a_minus_b": paired}} for the configs both raws hold."""
    out = {}
    for cfg in CONFIGS:
        if cfg not in a or cfg not in b:
            continue
        ea, eb = (episode_values(r[cfg]["per_task"], "goal_error_cm") for r in (a, b))
        if ea is None or eb is None:
            raise ValueError(f"{cfg}: both evaluations must store goal_error_cm (older ones do not)")
        if ea.keys() != eb.keys():
            raise ValueError(f"{cfg}: a and b hold different (task, seed) episodes; pairing needs the same")
        out[cfg] = {
            **{name: {**mean_se_median(list(e.values())),
                      "successes": sum(t["successes"] for t in r[cfg]["per_task"].values())}
               for name, e, r in (("a", ea, a), ("b", eb, b))},
            "a_minus_b": paired_difference(ea, eb, "a_closer"),
        }
    if not out:
        raise ValueError("the two evaluations share no config")
    return out


@dataclasses.dataclass(frozen=True)
class CompareArgs:
    a: tyro.conf.Positional[str]  # an evaluation JSON (benchmarks.run.evaluate --out)
    b: tyro.conf.Positional[str]  # another, of the same seeds
    out: str | None = None  # write the comparison here (JSON, with the command)


def main() -> None:
    args = tyro.cli(CompareArgs)
    raws = []
    for path in (args.a, args.b):
        with open(path) as f:
            raws.append(json.load(f)["raw"])
    result = compare(*raws)
    for cfg, r in result.items():
        p = r["a_minus_b"]
        print(f"{cfg}: a {r['a']['mean']:.2f} ± {r['a']['se']:.2f} cm ({r['a']['successes']}/{r['a']['n']}), "
              f"b {r['b']['mean']:.2f} ± {r['b']['se']:.2f} cm ({r['b']['successes']}/{r['b']['n']}), "
              f"a - b {p['mean']:+.2f} ± {p['se']:.2f} (a closer in {p['a_closer']}/{p['n']})")
    if args.out:
        write_json(args.out, {"command": "python -m benchmarks.analysis.compare " + " ".join(sys.argv[1:]),
                              "a": args.a, "b": args.b, "compare": result})
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
