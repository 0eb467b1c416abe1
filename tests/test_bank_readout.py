"""benchmarks.analysis.bank_readout at smoke size: the R^2 convention against float64 closed forms, then two
arms of a few steps on synthetic frames through the shipped MiniRecon (no rendering).

    JAX_PLATFORMS=cpu PYTHONPATH=. .venv/bin/python -m pytest tests/test_bank_readout.py -q

What is checked: a frozen arm's bank builder is not among its trained parameters while the read block's
W_Q moves; a trained arm's bank builder moves; every evaluation's attention statistics lie within their
softmax bounds (cell mass <= 3x3 mass <= 1, entropy <= ln P); the selection oracle's AUC and top-k hits
on an indicator feature and on noise; the raised-clamp arms build their graft with the clamp and init
applied together (init 10 > the default clamp 8 is refused on its own) and their attention is sharpened
by the raised gain (effective min(g, g_max) = 10 or 20, not 8); unknown arms are refused by name.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from benchmarks import policy
from benchmarks.analysis import bank_readout as R
from graft_jax.backbone import load_backbone
from graft_jax.graft import init_graft
from tests.test_train import synth_frames


def test_r2_closed_forms():
    """Exact prediction 1; the held-out mean 0; and one case by hand, per axis then averaged."""
    y = np.array([[0.0, 1.0], [1.0, 3.0], [2.0, 5.0], [3.0, 7.0]])
    assert R.r2(y, y) == 1.0
    assert abs(R.r2(np.broadcast_to(y.mean(0), y.shape), y)) < 1e-12
    pred = y + np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0], [-1.0, 2.0]])
    want = np.mean([1 - 2.0 / 5.0, 1 - 4.0 / 20.0])  # SST about the mean: 5 and 20
    assert abs(R.r2(pred, y) - want) < 1e-12


def test_selection_oracle_closed_forms():
    """A token carrying the 3x3 indicator in one feature: AUC 1 and every true cell in the top k; tokens of
    pure noise: AUC near 0.5 and top-k hits near chance k / P; a target out of view (-1) is left out."""
    grid = (6, 8)
    p_tok = grid[0] * grid[1]
    rng = np.random.default_rng(0)
    cell = rng.integers(0, p_tok, 60)
    cell[5] = -1
    ind = np.asarray(R._cell_masks(jnp.asarray(cell), grid)[1], np.float64)  # [n P]
    tokens = np.concatenate([ind[..., None], rng.normal(size=(60, p_tok, 3))], -1)
    res = R.selection_oracle(tokens[:40], cell[:40], tokens[40:], cell[40:], grid, alpha=1e-6)
    assert res["auc"] == 1.0 and res["top_k_hit"] == 1.0
    assert res["frames_fit"] == 39 and res["frames_held_out"] == 20
    rows = cell[40:] >= 0
    assert abs(res["chance_top_k"] - (ind[40:][rows].sum(1) / p_tok).mean()) < 1e-12
    noise = R.selection_oracle(tokens[:40, :, 1:], cell[:40], tokens[40:, :, 1:], cell[40:], grid)
    assert abs(noise["auc"] - 0.5) < 0.1 and noise["top_k_hit"] < 0.25


def test_distractor_oracle_closed_forms():
    """A token feature that is 1 on the target's cells: AUC 1 against the distractors' cells and the target
    first on every frame; the table's cells (neither) play no part, so a feature that tells only objects
    from the table scores AUC 0.5 (all ties) and never puts the target first. Frames without a distractor
    are left out; chance is the mean 1 / (1 + distractors)."""
    grid, n = (6, 8), 40
    p_tok = grid[0] * grid[1]
    rng = np.random.default_rng(1)
    nbr = lambda c: np.asarray(R._cell_masks(jnp.asarray(c), grid)[1], np.float64)  # noqa: E731
    target = nbr(np.full(n, 1 * 8 + 1))
    dis = np.stack([nbr(np.full(n, 4 * 8 + 5)), nbr(np.full(n, 1 * 8 + 6))], 1)
    dis[::2, 1] = 0.0  # every other frame shows one distractor
    dis[3] = 0.0  # and one frame none
    obj = target + dis.sum(1)
    tokens = np.concatenate([target[..., None], obj[..., None], rng.normal(size=(n, p_tok, 2))], -1)
    res = R.distractor_oracle(tokens[:20], (target[:20], dis[:20]), tokens[20:], (target[20:], dis[20:]),
                              alpha=1e-6)
    assert res["auc"] == 1.0 and res["target_first"] == 1.0
    assert res["frames_fit"] == 19 and res["frames_held_out"] == 20
    assert res["chance_first"] == pytest.approx((1 / 2 + 1 / 3) / 2)
    blind = R.distractor_oracle(tokens[:20, :, 1:2], (target[:20], dis[:20]), tokens[20:, :, 1:2],
                                (target[20:], dis[20:]))
    assert blind["auc"] == 0.5 and blind["target_first"] == 0.0


@pytest.fixture(scope="module")
def setup():
    backbone = load_backbone("benchmarks/assets/minirecon_cpu")
    cfg = policy.host_config("pi05_mini", tap_channels=tuple(backbone.tap_channels))
    grid = cfg.graft.bank.grid_hw
    f = synth_frames(8)
    # 0.7 m in front of the overhead view (synth_frames' cameras look along +z from z = 0.9)
    f["target"] = np.tile([0.05, 0.1, 1.6], (8, 1)) + np.random.default_rng(0).normal(0, 0.02, (8, 3))
    data = R.inputs(f, backbone, grid, tuple(cfg.image_hw))
    frame = policy.fit_frame_from(f, grid)
    y = jnp.asarray((f["target"] - f["target"].mean(0)) / f["target"].std(0), jnp.float32)  # as run() does
    return cfg, frame, data, y


@pytest.mark.slow
@pytest.mark.parametrize("arm", ["frozen_cosine", "sqrt_head_dim", "frozen_cosine_geometric_bias"])
def test_arm_trains_what_it_says(setup, arm):
    cfg, frame, data, y = setup
    a = R.ReadoutArgs(steps=3, batch=4, eval_every=3)
    rec, params = R.train_arm(R.ARMS[arm], cfg.graft, cfg.graft.host_width, frame, data, data, y, y,
                              np.ones(3), a)
    assert [c["step"] for c in rec["curve"]] == [0, 3]
    p_tok = cfg.graft.bank.num_tokens
    for c in rec["curve"]:
        assert np.isfinite(c["r2"]) and 0.0 <= c["mass_cell"] <= c["mass_3x3"] <= 1.0 + 1e-6
        assert 0.0 <= c["entropy"] <= np.log(p_tok) + 1e-4
    g0 = init_graft(R.arm_graft_config(R.ARMS[arm], cfg.graft), a.seed)
    leaves = lambda tree: {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(tree)}  # noqa: E731
    flat, init = leaves(params.to_pure_dict()), leaves({"graft": nnx.state(g0).to_pure_dict()})
    bank = [k for k in init if "'bank'" in k]
    attn = [k for k in init if "['blocks'][0]['primary']['w_q']" in k]  # the block read (ReadoutArgs.block)
    assert bank and attn
    if R.ARMS[arm].train_bank:
        assert any(not np.array_equal(flat[k], init[k]) for k in bank)
    else:
        assert not any(k in flat for k in bank)  # frozen: not among the trained parameters at all
    assert all(not np.array_equal(flat[k], init[k]) for k in attn)
    geo = [k for k in init if "['blocks'][0]['primary']['geo_" in k]  # the bias's query map and sigma
    assert len(geo) == (2 if R.ARMS[arm].geometric_bias else 0)
    assert all(not np.array_equal(flat[k], init[k]) for k in geo)  # both train (W_geo moves off zero)


@pytest.mark.slow
@pytest.mark.parametrize("arm,gain", [("frozen_cosine_gain10_clamp100", 10.0),
                                      ("frozen_cosine_gain20_clamp100", 20.0)])
def test_raised_clamp_arm_attends_with_its_gain(arm, gain):
    """The arm's GraftConfig (built by the function train_arm uses) carries its init and clamp; the paper's
    arms keep clamp 8; and the arm's attention is that of effective gain `gain`: the graft's cosine logits
    are min(g, g_max) * cos, so log-attention about its mean over the P cells is gain / 8 times that of
    the same weights clamped at 8 (an arm whose clamp was dropped would give a ratio of 1)."""
    backbone = load_backbone("benchmarks/assets/minirecon_cpu")
    base = policy.host_config("pi05_mini", tap_channels=tuple(backbone.tap_channels)).graft
    assert base.logit_gain_max == 8.0 and R.Arm().logit_gain_max == 8.0
    with pytest.raises(ValueError, match="logit_gain_init"):
        dataclasses.replace(base, logit_gain_init=gain)  # the init alone, above the default clamp
    assert R.arm_graft_config(R.ARMS["frozen_cosine_gain8"], base).logit_gain_max == 8.0
    g = R.arm_graft_config(R.ARMS[arm], base)
    assert (g.logit_gain_init, g.logit_gain_max, g.logit_scale) == (gain, 100.0, "cosine")
    assert not R.ARMS[arm].train_bank
    model = R.Readout(init_graft(g, 0), g.host_width, 0, rngs=nnx.Rngs(1))
    read = model.graft.blocks[0].primary  # the cross-attention the readout's block 0 uses
    np.testing.assert_array_equal(np.minimum(np.asarray(read.logit_gain[...]), read.gain_max), gain)
    twin = nnx.clone(model)  # the same weights (the gain itself included) under the paper's clamp
    twin.graft.blocks[0].primary.gain_max = 8.0
    banks = jax.random.normal(jax.random.key(0), (1, g.num_views, g.bank.num_tokens, g.width))
    logp, logp8 = (np.log(np.asarray(m(banks)[1], np.float64)) for m in (model, twin))
    centre = lambda x: x - x.mean(-1, keepdims=True)  # noqa: E731
    assert np.abs(centre(logp8)).max() > 0.1  # the attention is not uniform, so the ratio is measured
    np.testing.assert_allclose(centre(logp), gain / 8.0 * centre(logp8), rtol=1e-3, atol=1e-4)


def test_geometric_arms_build_the_bias_with_their_sigma():
    """The *_geometric_bias arms' GraftConfig (arm_graft_config, as train_arm builds it) has the bias, with
    sigma's init 0.1 m, or 0.5 m for the _sigma05 arm, whose log sigma the fresh graft starts at; the
    other arms have no bias."""
    base = policy.host_config("pi05_mini").graft
    for name, arm in R.ARMS.items():
        assert R.arm_graft_config(arm, base).geometric_bias == ("geometric_bias" in name), name
    wide = R.arm_graft_config(R.ARMS["frozen_cosine_geometric_bias_sigma05"], base)
    assert (wide.geometric_sigma_init, R.arm_graft_config(R.ARMS["frozen_cosine_geometric_bias"], base)
            .geometric_sigma_init) == (0.5, 0.1)
    read = init_graft(wide, 0).blocks[0].primary
    np.testing.assert_allclose(np.exp(np.asarray(read.geo_log_sigma[...])), 0.5, rtol=1e-6)


def test_unknown_arm_is_refused_before_any_work():
    with pytest.raises(ValueError, match="arms"):
        R.run(R.ReadoutArgs(arms=("cosine", "no_such_arm")), command="test")
