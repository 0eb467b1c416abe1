"""Evaluation results -> numbers, the paper-style table, the ablation bar chart, report files.

Results schema (what `benchmarks.run.evaluate` writes and this module reads), per mode and config:
  {"per_task": {task: {"successes": k, "n": n}}}   -> rate, binomial SE, averages.
Rates are in percent. The average over tasks weighs tasks equally (as the paper's averages) and
its SE is sqrt(sum_t SE_t^2) / T (independent tasks). matplotlib is imported only when plotting.

    python -m benchmarks.analysis.report --results benchmarks/results/<run>   # tables, goal errors
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from benchmarks.data.fileio import atomic_open, write_json, write_text
from graft_jax.modes import MODES

CONFIGS = ("clean", "randomized")
CONFIG_COLOURS = ("#5a9e6f", "#c8674a")  # the paper's green (Clean) and terracotta (Randomized)
LABELS = {"base": "base", "graft": "graft", "bank_off": "bank-off", "bank_shuffle": "bank-shuffle"}


def binomial_se(successes: int, n: int) -> float:
    """Standard error of a success rate, in percent: 100 sqrt(p (1 - p) / n)."""
    if n <= 0 or not 0 <= successes <= n:
        raise ValueError(
            f"binomial_se: expected 0 <= successes <= n and n > 0, got successes={successes}, n={n}"
        )
    p = successes / n
    return 100.0 * math.sqrt(p * (1.0 - p) / n)


def summarize(per_task: Mapping[str, Mapping[str, int]]) -> dict[str, Any]:
    """Per-task rate and SE (percent) plus the task-average and its SE."""
    if not per_task:
        raise ValueError("summarize: per_task is empty (expected {task: {'successes': k, 'n': n}})")
    tasks = {}
    for task, r in per_task.items():
        k, n = int(r["successes"]), int(r["n"])
        tasks[task] = {"successes": k, "n": n, "rate": 100.0 * k / n, "se": binomial_se(k, n)}
        if "median_goal_error_cm" in r:  # how near the failures came (benchmarks.run.evaluate)
            tasks[task]["median_goal_error_cm"] = float(r["median_goal_error_cm"])
    T = len(tasks)
    avg = sum(t["rate"] for t in tasks.values()) / T
    avg_se = math.sqrt(sum(t["se"] ** 2 for t in tasks.values())) / T
    return {"per_task": tasks, "avg": avg, "avg_se": avg_se}


def config_pair(raw: Mapping[str, Mapping[str, Any]]) -> tuple[str, str]:
    """A run's (Clean, Randomized) config names from raw[mode][config]: the suite's CONFIGS, or "clean" and
    the one probe config (benchmarks.tasks.PROBE_CONFIGS) that stands in Randomized's role."""
    other = sorted({c for by_cfg in raw.values() for c in by_cfg} - {"clean"})
    return ("clean", other[0]) if len(other) == 1 else CONFIGS


def summarize_all(raw: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> dict[str, Any]:
    """raw[mode][config]["per_task"] -> the same nesting with summaries, plus gaps and deltas; "configs"
    names the run's (Clean, Randomized) pair (config_pair), which every table of the summary reads."""
    configs = config_pair(raw)
    out: dict[str, Any] = {"configs": list(configs), "modes": {}}
    for mode, by_cfg in raw.items():
        out["modes"][mode] = {cfg: summarize(r["per_task"]) for cfg, r in by_cfg.items()}
        if all(c in by_cfg for c in configs):
            m = out["modes"][mode]
            m["gap"] = m[configs[0]]["avg"] - m[configs[1]]["avg"]  # Clean - Randomized
    if "base" in out["modes"] and "graft" in out["modes"]:
        out["delta"] = {
            cfg: out["modes"]["graft"][cfg]["avg"] - out["modes"]["base"][cfg]["avg"]
            for cfg in configs
            if cfg in out["modes"]["graft"] and cfg in out["modes"]["base"]
        }
    return out


def summary_configs(summary: Mapping[str, Any]) -> tuple[str, str]:
    """The (Clean, Randomized) pair a summarize_all summary was made over (summaries written before the
    key existed: the suite's)."""
    return tuple(summary.get("configs", CONFIGS))


def pooled_diff_se(a: Mapping[str, Any], b: Mapping[str, Any]) -> float:
    """SE (points) of avg(a) - avg(b) for two summarize() results over the same tasks.

    Per task the pooled two-proportion SE sqrt(p (1 - p) (1/n_a + 1/n_b)), p pooled over both arms,
    then combined as the averages are (sqrt of the summed variances / T). Unlike the plug-in SE it is
    not 0 when one arm sits at 0% or 100%.
    """
    if set(a["per_task"]) != set(b["per_task"]):
        raise ValueError(f"pooled_diff_se: tasks differ: {sorted(a['per_task'])} vs {sorted(b['per_task'])}")
    var = 0.0
    for task, ta in a["per_task"].items():
        tb = b["per_task"][task]
        p = (ta["successes"] + tb["successes"]) / (ta["n"] + tb["n"])
        var += (100.0**2) * p * (1.0 - p) * (1.0 / ta["n"] + 1.0 / tb["n"])
    return math.sqrt(var) / len(a["per_task"])


def claims(summary: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The paper's claims on a base/graft/bank-off/bank-shuffle run, each checked: holds True/False/None.

    1-2. graft - base >= 2 pooled SE on the Clean and on the Randomized average;
    3. bank-off below graft and 4. bank-shuffle below bank-off (each config's average, both configs);
    5. the graft narrows the Clean - Randomized gap. None: the modes it needs were not evaluated.
    """
    m, configs = summary["modes"], summary_configs(summary)
    out = []
    for cfg in configs:
        text = f"graft - base >= 2 pooled SE on the {cfg} average"
        if "graft" in m and "base" in m and cfg in m["graft"] and cfg in m["base"]:
            d = m["graft"][cfg]["avg"] - m["base"][cfg]["avg"]
            se = pooled_diff_se(m["graft"][cfg], m["base"][cfg])
            out.append({"claim": text, "holds": bool(se > 0 and d >= 2 * se),
                        "detail": f"{d:+.1f} points, pooled SE {se:.1f} ({d / se if se else 0:+.1f} SE)"})
        else:
            out.append({"claim": text, "holds": None, "detail": "not evaluated"})
    for lo, hi in (("bank_off", "graft"), ("bank_shuffle", "bank_off")):
        text = f"{LABELS[lo]} below {LABELS[hi]} (both configs)"
        if lo in m and hi in m:
            ds = {c: m[hi][c]["avg"] - m[lo][c]["avg"] for c in configs if c in m[lo] and c in m[hi]}
            detail = ", ".join(f"{c}: {LABELS[hi]} - {LABELS[lo]} = {d:+.1f} (pooled SE "
                               f"{pooled_diff_se(m[hi][c], m[lo][c]):.1f})" for c, d in ds.items())
            holds = bool(ds) and all(d > 0 for d in ds.values())
            out.append({"claim": text, "holds": holds, "detail": detail})
        else:
            out.append({"claim": text, "holds": None, "detail": "not evaluated"})
    text = "the graft narrows the Clean - Randomized gap"
    if "gap" in m.get("graft", {}) and "gap" in m.get("base", {}):
        gb, gg = m["base"]["gap"], m["graft"]["gap"]
        detail = f"gap {gb:.1f} (base) -> {gg:.1f} (graft)"
        out.append({"claim": text, "holds": bool(gg < gb), "detail": detail})
    else:
        out.append({"claim": text, "holds": None, "detail": "not evaluated"})
    return out


def claims_markdown(rows: list[dict[str, Any]]) -> str:
    word = {True: "holds", False: "**fails**", None: "not checked"}
    lines = ["| claim | result | numbers |", "|---|---|---|"]
    lines += [f"| {r['claim']} | {word[r['holds']]} | {r['detail']} |" for r in rows]
    return "\n".join(lines)


def table_markdown(summary: Mapping[str, Any]) -> str:
    """The paper's Table libero-robotwin row (base -> graft with signed change) + ablations + gap."""
    modes, configs = summary["modes"], summary_configs(summary)
    lines = [f"| Model | {configs[0].capitalize()} | {configs[1].capitalize()} | Clean-Rand gap |",
             "|---|---|---|---|"]
    if "base" in modes and "graft" in modes:
        cells = []
        for cfg in configs:
            b, g = modes["base"][cfg], modes["graft"][cfg]
            d = g["avg"] - b["avg"]
            cells.append(f"{b['avg']:.1f} -> **{g['avg']:.1f}** ({d:+.1f})")
        gap = f"{modes['base']['gap']:.1f} -> {modes['graft']['gap']:.1f}"
        lines.append(f"| base -> graft | {cells[0]} | {cells[1]} | {gap} |")
    for mode in MODES:
        if mode in modes:
            c, r = modes[mode][configs[0]], modes[mode][configs[1]]
            lines.append(
                f"| {LABELS[mode]} | {c['avg']:.1f} ± {c['avg_se']:.1f} | {r['avg']:.1f} ± {r['avg_se']:.1f} "
                f"| {modes[mode]['gap']:.1f} |"
            )
    return "\n".join(lines)


def per_task_markdown(summary: Mapping[str, Any]) -> str:
    """One row per task: rate ± SE (successes/n, median final goal error) for every mode and config."""
    modes, configs = [m for m in MODES if m in summary["modes"]], summary_configs(summary)
    first = summary["modes"][modes[0]]
    tasks = list(first[configs[0]]["per_task"])
    head = "| Task | " + " | ".join(f"{LABELS[m]} {c[:5]}" for m in modes for c in configs) + " |"
    lines = [head, "|---" * (1 + len(modes) * len(configs)) + "|"]
    for t in tasks:
        cells = []
        for m in modes:
            for c in configs:
                r = summary["modes"][m][c]["per_task"][t]
                err = f", {r['median_goal_error_cm']:.1f} cm" if "median_goal_error_cm" in r else ""
                cells.append(f"{r['rate']:.0f} ± {r['se']:.0f} ({r['successes']}/{r['n']}{err})")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def bar_chart(summary: Mapping[str, Any], path: str, title: str = "") -> str:
    """Figure ablations (a): reference graft, base, bank-off, bank-shuffle; equal-width Clean (green)
    and Randomized (terracotta) bars overlapping at each configuration, on a shared baseline
    (the paper's 25%, lowered to 0 when a rate falls below it)."""
    import matplotlib  # lazy: optional dependency

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: optional dependency

    modes = [m for m in ("graft", "base", "bank_off", "bank_shuffle") if m in summary["modes"]]
    configs = summary_configs(summary)
    vals = {c: [summary["modes"][m][c]["avg"] for m in modes] for c in configs}
    ses = {c: [summary["modes"][m][c]["avg_se"] for m in modes] for c in configs}
    base = 25.0 if min(vals[configs[0]] + vals[configs[1]]) >= 25.0 else 0.0
    colours = dict(zip(configs, CONFIG_COLOURS, strict=True))
    fig, ax = plt.subplots(figsize=(1.3 * len(modes) + 1.5, 3.0), dpi=150)
    x = list(range(len(modes)))
    for c, off, alpha in ((configs[0], -0.08, 0.85), (configs[1], 0.08, 0.75)):
        heights = [v - base for v in vals[c]]
        xs = [i + off for i in x]
        ax.bar(
            xs,
            heights,
            width=0.5,
            bottom=base,
            color=colours[c],
            alpha=alpha,
            label=c.capitalize(),
            yerr=ses[c],
            capsize=2,
            error_kw={"elinewidth": 0.8},
        )
        for xi, v, se in zip(xs, vals[c], ses[c], strict=True):
            ax.text(
                xi + 2.5 * off,
                v + se + 1.0,
                f"{v:.1f}",
                ha="center",
                va="bottom",
                fontsize=6,
                color=colours[c],
            )
    ax.set_xticks(x, [LABELS[m] for m in modes])
    ax.set_ylim(base, 100)
    ax.set_ylabel("SR (%)")
    ax.spines[["top", "right"]].set_visible(False)
    ax.legend(frameon=False, fontsize=7)
    if title:
        ax.set_title(title, fontsize=8)
    return save_figure(fig, path)


def save_figure(fig, path: str, *, dpi: float | None = None, tight: bool = True) -> str:
    """Lay out (unless tight=False: a figure placed in pixels), write and close a matplotlib figure as a
    PNG at dpi (default the figure's); returns path.

    Not fig.savefig: Agg writes RGBA at zlib level 6, and an opaque figure written as RGB at level 9 is
    about 16 % smaller, the same pixels. The committed figures count against the device's 64 MiB carry."""
    import matplotlib.pyplot as plt  # lazy: optional dependency
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    if tight:
        fig.tight_layout()
    if dpi is not None:
        fig.set_dpi(dpi)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    write_png(path, rgba[..., :3] if (rgba[..., 3] == 255).all() else rgba)
    plt.close(fig)
    return path


def write_png(path: str, image: np.ndarray) -> None:
    """An RGB or RGBA uint8 image [h w c] as a PNG at zlib level 9, written atomically."""
    import cv2

    code = cv2.COLOR_RGB2BGR if image.shape[-1] == 3 else cv2.COLOR_RGBA2BGRA
    ok, png = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(image), code),
                           [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    with atomic_open(path, "wb") as f:
        f.write(png.tobytes())


def write_report(
    run_dir: str,
    raw: Mapping[str, Any],
    info: Mapping[str, Any] | None = None,
    sections: Sequence[tuple[str, str]] = (),
    extra_info: Mapping[str, Any] | None = None,
) -> dict[str, str]:
    """results.json, report.md and ablations.png under run_dir, each written once; returns their paths.

    info becomes report.md's header list and results.json's info; sections (title, markdown) end
    report.md; extra_info joins results.json's info only (after info's keys).
    """
    os.makedirs(run_dir, exist_ok=True)
    summary = summarize_all(raw)
    info = dict(info or {})
    paths = {
        "results": os.path.join(run_dir, "results.json"),
        "report": os.path.join(run_dir, "report.md"),
        "figure": os.path.join(run_dir, "ablations.png"),
    }
    write_json(paths["results"], {"info": {**info, **dict(extra_info or {})}, "raw": raw, "summary": summary,
                                  "claims": claims(summary), "goal_error": goal_error(raw)})
    bar_chart(summary, paths["figure"], title=str(info.get("title", "")))
    md = [f"# {info.get('title', 'spatial-graft run')}", ""]
    for k, v in info.items():
        if k != "title":
            md.append(f"- {k}: {v}")
    md += [
        "",
        "## Success rate (%), task average ± binomial SE",
        "",
        table_markdown(summary),
        "",
        "## Per task",
        "",
        per_task_markdown(summary),
        "",
        "![ablations](ablations.png)",
        "",
        "## The claims, checked",
        "",
        claims_markdown(claims(summary)),
        "",
        "## Distance to the goal (Task.goal_error, cm at the episode's end)",
        "",
        goal_error_markdown(goal_error(raw)),
        "",
    ]
    for title, body in sections:
        md += [f"## {title}", "", body, ""]
    write_text(paths["report"], "\n".join(md))
    return paths


def goal_error(raw: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The continuous companion of the success table: Task.goal_error (cm) at each episode's end.

    Per config and mode: mean ± SE and median over every (task, seed) episode; the distance at reset
    (the same for every mode: same seeds) where the evaluation stored it; and the paired differences
    graft - X (X = base, bank-off, bank-shuffle) over the same (task, seed) episodes, mean ± SE of the
    per-episode difference, and base - bank-off ("base_paired": what the fair base's training bought over
    the graft's host without its banks, which for a graft-only arm is the start). Pairing removes the
    scene-to-scene spread both arms share, so it resolves differences that a success rate stuck at 0 cannot.
    """
    out: dict[str, Any] = {}
    for cfg in config_pair(raw):
        errors = {m: episode_values(r[cfg]["per_task"], "goal_error_cm") for m, r in raw.items() if cfg in r}
        errors = {m: e for m, e in errors.items() if e is not None}
        if not errors:
            continue
        row: dict[str, Any] = {"modes": {m: mean_se_median(list(e.values())) for m, e in errors.items()}}
        starts = (episode_values(r[cfg]["per_task"], "start_goal_error_cm") for r in raw.values()
                  if cfg in r)
        start = next((s for s in starts if s is not None), None)
        if start is not None:
            row["start"] = mean_se_median(list(start.values()))
        for arm, others, key in (("graft", ("base", "bank_off", "bank_shuffle"), "paired"),
                                 ("base", ("bank_off",), "base_paired")):
            if arm not in errors:
                continue
            a, row[key] = errors[arm], {}
            for m in others:
                if m in errors and errors[m].keys() == a.keys() and len(a) > 1:
                    row[key][m] = paired_difference(a, errors[m], f"{arm}_closer")
        out[cfg] = row
    return out


def goal_error_markdown(ge: Mapping[str, Any]) -> str:
    """goal_error(raw) as a table: cm from the goal (mean ± SE, median); the graft's paired differences."""
    if not ge:
        return "No goal errors stored (evaluations made before Task.goal_error)."
    cfgs = list(ge)
    lines = ["| cm from the goal | " + " | ".join(cfgs) + " |", "|---|" + "---|" * len(cfgs)]

    def stat(s):
        return "" if s is None else f"{s['mean']:.2f} ± {s['se']:.2f} (median {s['median']:.2f})"

    if any("start" in ge[c] for c in cfgs):
        lines.append("| at reset | " + " | ".join(stat(ge[c].get("start")) for c in cfgs) + " |")
    for m in MODES:
        if any(m in ge[c]["modes"] for c in cfgs):
            lines.append(f"| {LABELS[m]} | " + " | ".join(stat(ge[c]["modes"].get(m)) for c in cfgs) + " |")
    for arm, m, key in (("graft", "base", "paired"), ("graft", "bank_off", "paired"),
                        ("graft", "bank_shuffle", "paired"), ("base", "bank_off", "base_paired")):
        cells = [ge[c].get(key, {}).get(m) for c in cfgs]
        if any(cells):
            lines.append(f"| {LABELS[arm]} - {LABELS[m]}, paired | " + " | ".join(
                "" if p is None else f"{p['mean']:+.2f} ± {p['se']:.2f} "
                f"({p['mean'] / max(p['se'], 1e-12):+.1f} SE; "
                f"{LABELS[arm]} closer in {p[arm + '_closer']}/{p['n']})"
                for p in cells) + " |")
    return "\n".join(lines)


def episode_values(per_task: Mapping[str, Mapping[str, Any]], key: str) -> dict[tuple, float] | None:
    """{(task, seed): value} of a per-episode list, or None when any task lacks it."""
    if not per_task or not all(key in t for t in per_task.values()):
        return None
    return {(task, s): float(v) for task, t in per_task.items()
            for s, v in zip(t["seeds"], t[key], strict=True)}


def paired_difference(a: Mapping[tuple, float], b: Mapping[tuple, float], closer: str) -> dict[str, Any]:
    """a - b over the same (task, seed) episodes: mean ± SE of the per-episode difference, n, and under
    `closer` the number of episodes where a ends closer (a smaller value)."""
    d = np.array([a[k] - b[k] for k in sorted(a)])
    return {"mean": float(d.mean()), "se": float(d.std(ddof=1) / np.sqrt(len(d))), "n": len(d),
            closer: int(np.sum(d < 0))}


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the input order: the i-th smallest p (from 0) times m - i,
    made monotone and capped at 1. Rejecting where the adjusted p < alpha holds the family-wise error at
    alpha over all m tests, whatever their dependence."""
    m = len(p_values)
    out, running = [0.0] * m, 0.0
    for rank, i in enumerate(sorted(range(m), key=lambda i: p_values[i])):
        running = max(running, min(1.0, (m - rank) * p_values[i]))
        out[i] = running
    return out


def z_two_sided_p(z: float) -> float:
    """Two-sided normal p-value of a z score: erfc(|z| / sqrt 2)."""
    return math.erfc(abs(z) / math.sqrt(2.0))


def mean_se_median(values: Sequence[float]) -> dict[str, float]:
    x = np.asarray(values, np.float64)
    se = float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0
    return {"mean": float(x.mean()), "se": se, "median": float(np.median(x)), "n": len(x)}


def verdict(summary: dict) -> str:
    """Plain words on graft vs base per config: separated only when |delta| >= 2 SE of the difference
    (pooled_diff_se: the pooled two-proportion SE, averaged over tasks as the table is)."""
    modes = summary["modes"]
    if "base" not in modes or "graft" not in modes:
        return "no base/graft pair evaluated"
    out = []
    for cfg in summary_configs(summary):
        if cfg not in modes["graft"] or cfg not in modes["base"]:
            continue
        g, b = modes["graft"][cfg], modes["base"][cfg]
        d = g["avg"] - b["avg"]
        se = pooled_diff_se(g, b)
        n = sum(t["n"] for t in g["per_task"].values())
        if se == 0.0:
            word = "not separated (both arms at the same bound, 0% or 100%)"
        elif abs(d) >= 2.0 * se:
            word = f"separated ({'graft above' if d > 0 else 'graft below'} base by more than 2 SE)"
        else:
            word = "not separated (|difference| < 2 SE): this run cannot tell graft from base"
        out.append(
            f"- {cfg}: graft - base = {d:+.1f} points, pooled SE of the difference {se:.1f} "
            f"(n = {n} episodes per arm): {word}."
        )
    return "\n".join(out)


def stage_table(rows: list[dict]) -> str:
    """Markdown table of StageClock rows with a total line."""
    lines = ["| stage | wall s | cpu s |", "|---|---|---|"]
    lines += [f"| {r['stage']} | {r['wall_s']:.0f} | {r['cpu_s']:.0f} |" for r in rows]
    lines.append(f"| total | {sum(r['wall_s'] for r in rows):.0f} | {sum(r['cpu_s'] for r in rows):.0f} |")
    return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class ReportArgs:
    """Re-read an experiment's results dir (its eval_<mode>.json files): success table and goal errors."""

    results: str  # e.g. benchmarks/results/experiment_cpu
    out: str | None = None  # goal-error JSON; default RESULTS/goal_error.json


def main() -> None:
    import tyro

    args = tyro.cli(ReportArgs)
    raw = {}
    for mode in MODES:
        path = os.path.join(args.results, f"eval_{mode}.json")
        if os.path.exists(path):
            with open(path) as f:
                raw[mode] = json.load(f)["raw"]
    if not raw:
        raise ValueError(f"results: no eval_<mode>.json under {args.results!r}")
    ge = goal_error(raw)
    print(table_markdown(summarize_all(raw)), goal_error_markdown(ge), sep="\n\n")
    out = args.out or os.path.join(args.results, "goal_error.json")
    command = "python -m benchmarks.analysis.report " + " ".join(sys.argv[1:])
    write_json(out, {"command": command, "goal_error": ge})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
