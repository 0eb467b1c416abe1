"""benchmarks.perf.train_step --vs-base on the tiny hosts: the base's step is timed in the same loop, and
the JSON's graft_over_base is the ratio of the two medians it records (nothing here is a speed limit).

  pytest tests/test_train_step_bench.py
"""

import json
import statistics

import pytest

from benchmarks.perf import train_step


@pytest.mark.slow  # three compiles of the tiny step: minutes on 2 cores
def test_vs_base_times_the_base_beside_the_graft_and_records_their_ratio(tmp_path):
    out = tmp_path / "ts.json"
    rec = train_step.main(["--host", "pi05_tiny", "--batch", "2", "--microbatches", "1", "--steps", "3",
                           "--vs-base", "--out", str(out)])
    saved = json.loads(out.read_text())
    assert saved["base_host"] == "pi05_tiny_base" and saved["host"] == "pi05_tiny"
    assert len(saved["base_step_s"]) == len(saved["step_s"]["trainer"]) == 3
    assert saved["base_step_s_median"] == statistics.median(saved["base_step_s"])
    assert saved["graft_over_base"] == pytest.approx(
        statistics.median(saved["step_s"]["trainer"]) / statistics.median(saved["base_step_s"]), rel=1e-12)
    assert saved["flops_xla_graft_over_base"] == pytest.approx(saved["flops_xla"] / saved["base_flops_xla"])
    assert saved["flops_xla_graft_over_base"] > 1  # the graft adds its bank and injection to the same host
    assert len(saved["trainer_iteration_s"]) == 3 and rec["device"]["platform"] == "cpu"
    with pytest.raises(ValueError, match="vs_base: expected a grafted host"):
        train_step.run("pi05_tiny_base", 2, 1, vs_base=True)
