"""benchmarks.analysis.report: binomial SEs (closed form), the paper-style table, report files."""

import json
import math

import pytest

from benchmarks.analysis import report


def _raw():
    # clean/randomized successes out of 20 for two tasks, per mode
    counts = {
        "base": ((10, 14), (8, 12)),
        "graft": ((16, 18), (15, 17)),
        "bank_off": ((9, 12), (6, 10)),
        "bank_shuffle": ((4, 6), (3, 5)),
    }
    return {
        m: {
            c: {
                "per_task": {
                    "touch_top": {"successes": k[0], "n": 20},
                    "stack_on": {"successes": k[1], "n": 20},
                }
            }
            for c, k in zip(("clean", "randomized"), ks, strict=True)
        }
        for m, ks in counts.items()
    }


def test_binomial_se_closed_form():
    assert report.binomial_se(10, 20) == pytest.approx(100 * math.sqrt(0.25 / 20))  # 11.18 %
    assert report.binomial_se(0, 20) == 0.0
    assert report.binomial_se(20, 20) == 0.0
    with pytest.raises(ValueError, match="successes"):
        report.binomial_se(21, 20)


def test_summary_averages_and_gap():
    s = report.summarize_all(_raw())
    base_c = s["modes"]["base"]["clean"]
    assert base_c["avg"] == pytest.approx((50 + 70) / 2)
    se = math.sqrt(report.binomial_se(10, 20) ** 2 + report.binomial_se(14, 20) ** 2) / 2
    assert base_c["avg_se"] == pytest.approx(se)
    assert s["modes"]["graft"]["gap"] == pytest.approx((80 + 90) / 2 - (75 + 85) / 2)  # 5.0
    assert s["delta"]["clean"] == pytest.approx(85.0 - 60.0)
    table = report.table_markdown(s)
    assert "60.0 -> **85.0** (+25.0)" in table and "50.0 -> **80.0** (+30.0)" in table
    assert "| bank-shuffle | 25.0 ±" in table


def test_a_probe_config_takes_randomized_s_role_in_every_table():
    """An experiment on ("clean", "randomized_geometry") reads as one on the suite: the same gap, deltas,
    claims and tables, under the probe config's name."""
    raw = {m: {("randomized_geometry" if c == "randomized" else c): r for c, r in by.items()}
           for m, by in _raw().items()}
    s, ref = report.summarize_all(raw), report.summarize_all(_raw())
    assert s["configs"] == ["clean", "randomized_geometry"] and ref["configs"] == ["clean", "randomized"]
    assert s["modes"]["graft"]["gap"] == pytest.approx(5.0) and s["delta"]["randomized_geometry"] == 30.0
    assert [c["holds"] for c in report.claims(s)] == [c["holds"] for c in report.claims(ref)]
    assert "| Model | Clean | Randomized_geometry |" in report.table_markdown(s)
    assert "50.0 -> **80.0** (+30.0)" in report.table_markdown(s)
    assert "- randomized_geometry: graft - base = +30.0 points" in report.verdict(s)
    assert report.config_pair(raw) == ("clean", "randomized_geometry")
    both = {**raw, "graft": {**raw["graft"], "randomized": _raw()["graft"]["randomized"]}}
    assert report.config_pair(both) == report.CONFIGS  # more than one besides clean: the suite's pair


def test_per_task_cells_carry_the_median_goal_error_when_evaluated():
    raw = _raw()
    raw["base"]["clean"]["per_task"]["touch_top"]["median_goal_error_cm"] = 3.46
    s = report.summarize_all(raw)
    assert s["modes"]["base"]["clean"]["per_task"]["touch_top"]["median_goal_error_cm"] == 3.46
    rows = report.per_task_markdown(s)
    assert "50 ± 11 (10/20, 3.5 cm)" in rows and "(14/20)" in rows  # stack_on has none: no distance


def test_write_report_files(tmp_path):
    paths = report.write_report(str(tmp_path / "run"), _raw(), {"title": "test run", "wall_s": 1.0})
    data = json.loads(open(paths["results"]).read())
    assert data["summary"]["modes"]["graft"]["randomized"]["avg"] == pytest.approx(80.0)
    assert data["summary"]["delta"]["randomized"] == pytest.approx(30.0)
    md = open(paths["report"]).read()
    assert "50.0 -> **80.0** (+30.0)" in md and "| touch_top |" in md
    with open(paths["figure"], "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_sections_end_the_report_and_extra_info_joins_results_only(tmp_path):
    rows = [{"stage": "train", "wall_s": 3.0, "cpu_s": 5.0}]
    paths = report.write_report(str(tmp_path / "run"), _raw(), {"title": "t", "wall_s": 1.0},
                                sections=[("Verdict", "- v"), ("Stages", report.stage_table(rows))],
                                extra_info={"stages": rows})
    md = open(paths["report"]).read()
    assert md.endswith("\n## Verdict\n\n- v\n\n## Stages\n\n| stage | wall s | cpu s |\n|---|---|---|\n"
                       "| train | 3 | 5 |\n| total | 3 | 5 |\n")
    assert "- stages:" not in md  # extra_info is not a header line
    info = json.loads(open(paths["results"]).read())["info"]
    assert list(info) == ["title", "wall_s", "stages"] and info["stages"] == rows


def test_verdict_separates_only_beyond_two_pooled_se():
    """_raw(): graft - base = +30 points on randomized; the pooled SE decides the words."""
    s = report.summarize_all(_raw())
    lines = report.verdict(s).splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["- clean", "- randomized"]
    for ln in lines:
        cfg = ln.split(":")[0][2:]
        g, b = s["modes"]["graft"][cfg], s["modes"]["base"][cfg]
        se = report.pooled_diff_se(g, b)
        assert ("separated (graft above" in ln) == (g["avg"] - b["avg"] >= 2 * se > 0)
    assert report.verdict({"modes": {"graft": {}}}) == "no base/graft pair evaluated"


def test_goal_error_pairs_episodes_by_task_and_seed():
    """Paired graft - X over (task, seed): mean and SE of the per-episode differences (closed form); the
    reset distance is read from whichever mode stored it; an old evaluation without errors is skipped."""
    def per_task(errs, start=None):
        out = {}
        for task, e in errs.items():
            out[task] = {"successes": 0, "n": len(e), "seeds": [1, 2, 3], "goal_error_cm": e}
            if start is not None:
                out[task]["start_goal_error_cm"] = start[task]
        return {"clean": {"per_task": out}}

    graft = {"touch_top": [1.0, 2.0, 3.0], "stack_on": [4.0, 4.0, 4.0]}
    base = {"touch_top": [2.0, 4.0, 3.0], "stack_on": [5.0, 7.0, 4.0]}  # graft - base: -1 -2 0 -1 -3 0
    start = {"touch_top": [10.0, 20.0, 30.0], "stack_on": [40.0, 50.0, 60.0]}
    raw = {"base": per_task(base, start), "graft": per_task(graft),
           "bank_off": {"clean": {"per_task": {"touch_top": {"successes": 0, "n": 3}}}}}  # before goal_error
    ge = report.goal_error(raw)["clean"]
    d = [-1.0, -2.0, 0.0, -1.0, -3.0, 0.0]
    mean = sum(d) / 6
    se = math.sqrt(sum((x - mean) ** 2 for x in d) / 5) / math.sqrt(6)
    p = ge["paired"]["base"]
    assert p["mean"] == pytest.approx(-7 / 6) and p["se"] == pytest.approx(se) and p["graft_closer"] == 4
    assert ge["modes"]["graft"]["mean"] == pytest.approx(3.0) and ge["modes"]["graft"]["median"] == 3.5
    assert ge["start"]["mean"] == pytest.approx(35.0) and "bank_off" not in ge["modes"]
    md = report.goal_error_markdown(report.goal_error(raw))
    assert "| graft - base, paired | -1.17 ± " in md and "| at reset | 35.00 ± " in md
    # base - bank-off: what the fair base's training bought over the graft's bare host.
    bank_off = {"touch_top": [2.0, 2.0, 2.0], "stack_on": [6.0, 6.0, 6.0]}  # base - it: 0 2 1 -1 1 -2
    ge = report.goal_error({**raw, "bank_off": per_task(bank_off)})["clean"]
    d = [0.0, 2.0, 1.0, -1.0, 1.0, -2.0]
    se = math.sqrt(sum((x - 1 / 6) ** 2 for x in d) / 5) / math.sqrt(6)
    p = ge["base_paired"]["bank_off"]
    assert p["mean"] == pytest.approx(1 / 6) and p["se"] == pytest.approx(se) and p["base_closer"] == 2
    assert "| base - bank-off, paired | +0.17 ± " in report.goal_error_markdown({"clean": ge})
    with pytest.raises(ValueError):  # pairs are by seed: a different seed list cannot be zipped
        report.goal_error({"graft": per_task({"touch_top": [1.0, 2.0]})})


def test_compare_pairs_two_evaluations_of_the_same_seeds():
    """benchmarks.analysis.compare: a - b per episode (closed form), successes summed over tasks; seeds must
    match."""
    from benchmarks.analysis.compare import compare

    def raw(errs, successes):
        task = {"successes": successes, "n": len(errs), "seeds": [7, 8, 9], "goal_error_cm": errs}
        return {"clean": {"per_task": {"touch_top": task}}}

    r = compare(raw([1.0, 5.0, 3.0], 2), raw([2.0, 2.0, 6.0], 0))["clean"]  # a - b: -1, 3, -3
    d = [-1.0, 3.0, -3.0]
    se = math.sqrt(sum((x + 1 / 3) ** 2 for x in d) / 2) / math.sqrt(3)
    assert r["a_minus_b"]["mean"] == pytest.approx(-1 / 3) and r["a_minus_b"]["se"] == pytest.approx(se)
    assert r["a_minus_b"]["a_closer"] == 2 and r["a"]["successes"] == 2
    assert r["b"]["mean"] == pytest.approx(10 / 3)
    other = raw([1.0, 2.0, 3.0], 0)
    other["clean"]["per_task"]["touch_top"]["seeds"] = [1, 2, 3]
    with pytest.raises(ValueError, match="different"):
        compare(raw([1.0, 5.0, 3.0], 2), other)


def test_report_cli_rereads_eval_files(tmp_path, monkeypatch, capsys):
    for mode, raw in _raw().items():
        (tmp_path / f"eval_{mode}.json").write_text(json.dumps({"eval": {}, "raw": raw}))
    monkeypatch.setattr("sys.argv", ["report", "--results", str(tmp_path)])
    report.main()
    assert "| graft | 85.0 ± " in capsys.readouterr().out  # (16 + 18) / 40 on clean
    assert json.loads((tmp_path / "goal_error.json").read_text())["goal_error"] == {}  # no errors stored
    monkeypatch.setattr("sys.argv", ["report", "--results", str(tmp_path / "none")])
    with pytest.raises(ValueError, match="results"):
        report.main()
