"""benchmarks.perf.scaling_curves at the smallest sizes: each curve's structure and the closed-form relations
between its fields (no wall-clock asserts: the times themselves depend on the machine's load)."""

from __future__ import annotations

import math

import pytest

from benchmarks.perf import scaling_curves as S

RATE = 1e9  # a fixed matmul rate: the floor is flops / RATE exactly


def _check_point(r: dict) -> None:
    assert r["s"] > 0
    assert r["floor_s"] == r["flops"] / RATE  # the floor, exactly
    assert r["over_floor"] == r["s"] / r["floor_s"]


@pytest.mark.slow  # ~1 min on 2 cores: a host, a train step, the renderer and two banks compile
def test_scaling_curves_smallest(tmp_path):
    chunk = S.chunk_curve("pi05_tiny", (1, 2), (1, 2), 1, RATE, num_steps=2)
    assert [(r["views"], r["batch"]) for r in chunk] == [(1, 1), (1, 2), (2, 1), (2, 2)]
    for r in chunk:
        _check_point(r)
    by = {(r["views"], r["batch"]): r["flops"] for r in chunk}
    for v in (1, 2):  # the analytic count is linear in the batch
        assert math.isclose(by[v, 2], 2 * by[v, 1], rel_tol=1e-12)
    assert by[2, 1] > by[1, 1]  # a second view adds image tokens and bank tokens

    train = S.train_curve("pi05_tiny", (2,), 1, RATE)
    (r,) = train
    _check_point(r)
    assert r["batch"] == 2 and r["microbatches"] == math.gcd(2, S.T.get_preset(S.HOST_PRESETS["pi05_tiny"])
                                                              .microbatches)
    assert r["samples_per_s"] == 2 / r["s"]
    assert r["flops_xla"] > 0

    sim = S.sim_curve((1, 2), 1, RATE)
    assert [r["batch"] for r in sim] == [1, 2]
    for r in sim:
        _check_point(r)
        assert r["frames_per_s"] == 3 * r["batch"] / r["s"]  # 3 cameras a state

    bank = S.bank_curve("pi05_tiny", 1, (2, 1), 1, RATE)
    assert [tuple(r["grid_hw"]) for r in bank] == [(9, 12), (18, 24)]
    assert [r["cells"] for r in bank] == [108, 432]
    for r in bank:
        _check_point(r)
    # every part of the build acts per cell (taps pooled first): 9x12 has a quarter of 18x24's cells
    assert bank[0]["flops"] / bank[1]["flops"] == pytest.approx(0.25, rel=0.05)

    rec = {**S.provenance("benchmarks.perf.scaling_curves"), "matmul_flops_per_s": RATE,
           "chunk_preset": "pi05_tiny", "train_host": "pi05_tiny", "bank_host": "pi05_tiny",
           "curves": {"chunk": chunk, "train_step": train, "sim": sim, "bank_build": bank}}
    table = S.format_table(rec)
    assert len(table.splitlines()) == 2 + len(chunk) + len(train) + len(sim) + len(bank)
    png = tmp_path / "curves.png"
    S.plot(rec, str(png))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
