"""benchmarks.perf.train_step --vs-base on the tiny hosts: the base's step is timed in the same loop, and
the JSON's graft_over_base is the ratio of the two medians it records (nothing here is a speed limit).
benchmarks.perf.graft_cost: its FLOP breakdown against closed forms (XLA's counts, no timing).

  pytest tests/test_train_step_bench.py
"""

import json
import math
import statistics

import pytest

from benchmarks.perf import graft_cost, train_step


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
    assert len(saved["trainer_losses"]) == 3 and all(math.isfinite(x) for x in saved["trainer_losses"])
    with pytest.raises(ValueError, match="vs_base: expected a grafted host"):
        train_step.run("pi05_tiny_base", 2, 1, vs_base=True)


# ----------------------------------------------------------------------------- benchmarks.perf.graft_cost
def _kernel_size(module) -> int:
    return int(module.kernel.size)


def test_graft_cost_analytic_counts_are_two_flops_per_weight_per_token():
    """The closed form from the modules' own weights: every bank token meets each per-token kernel once
    (2 FLOPs per weight), every grafted block's W_K and W_V of its view once; pooling 2x2 quarters them."""
    import jax
    from flax import nnx

    from benchmarks import policy
    from graft_jax.graft import Graft
    from hosts import GraftOverrides

    batch, cfg = 32, policy.host_config("dit_mini")
    g = nnx.eval_shape(lambda: Graft(cfg.graft, rngs=nnx.Rngs(0)))
    bk, V, P = g.bank, cfg.graft.bank.num_views, cfg.graft.bank.num_tokens
    tokens = batch * V * P
    ana = graft_cost.analytic_flops(cfg, batch, delta_calls=cfg.graft.num_blocks)
    per_token = sum(_kernel_size(m) for m in (*bk.tap_proj, bk.fuse, bk.geo_in, bk.geo_out, bk.film_gamma,
                                              bk.film_beta, bk.out_proj))
    assert ana["bank"]["fwd"] == 2 * tokens * per_token
    frozen_in = sum(_kernel_size(m) for m in (*bk.tap_proj, bk.geo_in))  # the taps and u take no gradient
    assert ana["bank"]["fwd_bwd"] == 3 * ana["bank"]["fwd"] - 2 * tokens * frozen_in
    kv_weights = sum(int(x.size) for blk in g.blocks for ca in (blk.primary, blk.aux)
                     for x in (ca.w_k, ca.w_v))  # [views, d, d] each: one view's matrices per token
    assert ana["bank_kv"]["fwd"] == 2 * (tokens // V) * kv_weights
    assert ana["bank_kv"]["fwd_bwd"] == 3 * ana["bank_kv"]["fwd"]
    pooled_cfg = policy.host_config("dit_mini", graft=GraftOverrides(tap_pool=2))
    pooled = graft_cost.analytic_flops(pooled_cfg, batch, 2)
    for piece in ("bank", "bank.appearance", "bank.geometry", "bank.film_out", "bank_kv"):
        assert pooled[piece]["fwd"] * 4 == ana[piece]["fwd"], piece
    # delta: the d^2 terms do not shrink with the grid, the attention's P terms do
    assert ana["delta"]["fwd"] / 4 < pooled["delta"]["fwd"] < ana["delta"]["fwd"]
    assert jax.tree.leaves(ana) and all(v > 0 for v in jax.tree.leaves(ana))


@pytest.mark.slow  # compiles the K/V projection and two hosts' steps (~25 s on 2 loaded cores)
def test_graft_cost_xla_counts_the_kv_projection_as_its_closed_form():
    """XLA's count of dit_tiny's bank K/V projection, forward and forward + backward: the analytic matmul
    FLOPs plus under 20 % of norms; one train step calls the bank and its K/V once, delta once a block."""
    s = train_step._setup("dit_tiny", 2, 1, 2)
    xla, counts = graft_cost.piece_flops(s, ("bank_kv",))
    assert counts == {"bank": 1, "bank_kv": 1, "delta": s.cfg.graft.num_blocks}
    ana = graft_cost.analytic_flops(s.cfg, 2, counts["delta"])["bank_kv"]
    for part in ("fwd", "fwd_bwd"):
        assert ana[part] <= xla["bank_kv"][part] <= 1.2 * ana[part], part


@pytest.mark.slow  # the tiny graft and base train steps compiled, at two grids
def test_graft_cost_pieces_explain_the_added_flops(tmp_path):
    out = tmp_path / "gc.json"
    rec = graft_cost.main(["--host", "dit_tiny", "--batch", "2", "--tap-pools", "1", "2", "--out", str(out)])
    saved = json.loads(out.read_text())
    assert saved["base_host"] == "dit_tiny_base" and saved["device"]["platform"] == "cpu"
    assert [g["grid_hw"] for g in saved["grids"]] == [[18, 24], [9, 12]]
    for g in rec["grids"]:
        added = g["step_flops_xla"] - g["base_step_flops_xla"]
        assert g["added_flops_xla"] == added > 0
        explained = sum(g["pieces"][p]["xla_fwd_bwd"] for p in graft_cost.ADDED_PIECES)
        assert explained <= added  # the pieces are inside what the graft adds, the rest is "other"
        assert g["other_fraction_of_added"] == pytest.approx(1 - explained / added)
        bank = g["pieces"]["bank"]["xla_fwd_bwd"]
        assert bank == pytest.approx(sum(g["pieces"][p]["xla_fwd_bwd"] for p in
                                         ("bank.appearance", "bank.geometry", "bank.film_out")))
    full, pooled = (g["pieces"] for g in saved["grids"])
    # the K/V's every op is per bank cell: the 9x12 bank's forward is the 18x24 bank's over 4 exactly (its
    # backward up to the parameter-sized weight-gradient terms)
    assert full["bank_kv"]["xla_fwd"] == 4 * pooled["bank_kv"]["xla_fwd"]
    assert full["bank_kv"]["xla_fwd_bwd"] == pytest.approx(4 * pooled["bank_kv"]["xla_fwd_bwd"], rel=1e-3)
    for pieces in (full, pooled):  # XLA: the matmuls plus under 20 % of norms, softmax and GELU
        for p in ("bank", "bank_kv", "delta"):
            for part in ("fwd", "fwd_bwd"):
                ana = pieces[p][f"analytic_{part}"]
                assert ana <= pieces[p][f"xla_{part}"] <= 1.2 * ana, (p, part)
    assert saved["grids"][1]["added_flops_xla"] < saved["grids"][0]["added_flops_xla"]
