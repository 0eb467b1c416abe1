"""hosts.dit, the DiT-style action expert, and the host contract both hosts implement.

- the DiT velocity against a float64 NumPy reference of the adaLN-Zero blocks, the time MLP and the final
  layer, on perturbed (trained-like) weights; a fresh DiT outputs v = 0 (zero-initialised adaLN and head);
- the observation tokens against their definition (image tokens + view embedding | text | state token);
- the invariant on every host: with zero banks the grafted host's actions equal the ungrafted host's
  bitwise, for the same weights and noise (pi05 and dit, with and without bridges), and the CLI;
- the contract: both modules are graft_jax.host.GraftedHost, the graft sees H before each grafted block;
- the full-size presets' grafts: Fast-WAM's blocks 20-29, the wide host's 62.9M of bridges (paper
  Table param-cost);
- the registry: names route to their family, bad input is a ValueError naming the field.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import hosts
from graft_jax.cost import bridge_formula, count_params, injection_formula
from graft_jax.host import GraftedHost, check_host
from graft_jax.invariant import perturb_params
from graft_jax.nnx_utils import jit_split
from hosts.core.encoders import tokenize
from hosts.core.flow import graft_inputs
from hosts.dit import DiT, embed_obs, encode, velocity


@functools.cache
def fresh(preset: str):
    """(cfg, fresh host) of a preset, built once per test session."""
    cfg = hosts.get_preset(preset)
    return cfg, hosts.create_host(cfg, seed=0)


def jitted(fn, model):
    """fn(model, *args) compiled once over the model's state (graft_jax.nnx_utils.jit_split)."""
    run, state = jit_split(fn, model)
    return lambda *args: run(state, *args)


def make_obs(cfg, b: int = 2, seed: int = 0) -> hosts.Observation:
    r = np.random.default_rng(seed)
    h, w = cfg.image_hw
    v = cfg.num_views
    tok, tmask = tokenize(["touch the top of the red box"] * b, cfg.max_text_tokens)
    K = np.tile(np.array([[80, 0, w / 2], [0, 80, h / 2], [0, 0, 1]], np.float32), (b, v, 1, 1))
    T = np.tile(np.eye(4, dtype=np.float32), (b, v, 1, 1))
    T[..., 2, 3] = 0.9
    g = cfg.graft.bank if cfg.graft is not None else None
    taps = None if g is None else tuple(
        r.normal(size=(b, v, g.tap_tokens, c)).astype(np.float32) for c in g.tap_channels)
    return hosts.Observation(
        images=r.uniform(-1, 1, (b, v, h, w, 3)).astype(np.float32), image_masks=np.ones((b, v), bool),
        state=r.uniform(-1, 1, (b, cfg.state_dim)).astype(np.float32), tokens=tok, token_mask=tmask,
        depth=r.uniform(0.5, 0.9, (b, v, h, w)).astype(np.float32), K=K, T_cam_to_world=T, taps=taps)


# ----------------------------------------------------------------------------- float64 reference
def _p(x) -> np.ndarray:
    return np.asarray(x[...], np.float64)


def _ln(x, scale=None, bias=None, eps=1e-6):
    y = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + eps)
    return y * (1.0 if scale is None else scale) + (0.0 if bias is None else bias)


def _lin(x, m):
    y = x @ _p(m.kernel) + (_p(m.bias) if m.bias is not None else 0.0)
    if isinstance(m, nnx.LoRALinear):  # + x A B, the adapter's low-rank path (no alpha scaling)
        y = y + (x @ _p(m.lora.lora_a)) @ _p(m.lora.lora_b)
    return y


def _swish(x):
    return x / (1 + np.exp(-x))


def _mha(q, k, v, heads, key_mask=None):
    b, t, d = q.shape
    hd = d // heads
    q, k, v = (a.reshape(a.shape[0], a.shape[1], heads, hd) for a in (q, k, v))
    logits = np.einsum("bthd,bshd->bhts", q, k) / np.sqrt(hd)
    if key_mask is not None:
        logits = np.where(key_mask[:, None, None, :], logits, -np.inf)
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    return np.einsum("bhts,bshd->bthd", p, v).reshape(b, t, d)


def reference_velocity(model: DiT, tokens, mask, x_t, t):
    """hosts.dit.model's docstring, line by line, in float64 (no graft)."""
    W = model.cfg.width
    frac = np.linspace(0.0, 1.0, W // 2)
    period = 4e-3 * (4.0 / 4e-3) ** frac
    arg = t[:, None] * (1.0 / period * 2 * np.pi)[None]
    emb = np.concatenate([np.sin(arg), np.cos(arg)], -1)
    cond = _swish(_lin(_swish(_lin(emb, model.time_mlp_in)), model.time_mlp_out))
    x = _lin(x_t, model.action_in_proj) + _p(model.action_pos)[None]
    for blk in model.blocks:
        s1, c1, g1, s2, c2, g2 = np.split(_lin(cond / (1 + np.exp(-cond)), blk.ada)[:, None], 6, -1)
        h = _ln(x) * (1 + c1) + s1
        q, k, v = np.split(_lin(h, blk.qkv), 3, -1)
        x = x + g1 * _lin(_mha(q, k, v, model.cfg.num_heads), blk.attn_out)
        q = _lin(_ln(x, _p(blk.norm_ca.scale), _p(blk.norm_ca.bias)), blk.ca_q)
        k, v = np.split(_lin(tokens, blk.ca_kv), 2, -1)
        x = x + _lin(_mha(q, k, v, model.cfg.num_heads, mask), blk.ca_out)
        h = _ln(x) * (1 + c2) + s2
        a = _lin(h, blk.mlp_in)
        gelu = 0.5 * a * (1 + np.tanh(np.sqrt(2 / np.pi) * (a + 0.044715 * a**3)))
        x = x + g2 * _lin(gelu, blk.mlp_out)
    shift, scale = np.split(_lin(_swish(cond), model.final_ada)[:, None], 2, -1)
    return _lin(_ln(x) * (1 + scale) + shift, model.action_out_proj)


@pytest.fixture(scope="module")
def trained_like():
    """dit_tiny_base with every parameter perturbed (adaLN gates and the head no longer zero)."""
    cfg, model = fresh("dit_tiny_base")
    return cfg, perturb_params(model, seed=1, std=0.2)


@pytest.fixture(scope="module")
def lora_like():
    """dit_tiny_base with rank-2 adapters, every parameter perturbed (B no longer zero)."""
    cfg = hosts.get_preset("dit_tiny_base").replace(lora_rank=2)
    return cfg, perturb_params(hosts.create_host(cfg, seed=0), seed=2, std=0.2)


@pytest.mark.parametrize("which", ["trained_like", pytest.param("lora_like", marks=pytest.mark.slow)])
def test_velocity_matches_a_float64_reference(which, request):
    cfg, model = request.getfixturevalue(which)
    obs = make_obs(cfg)
    obs = dataclasses.replace(obs, token_mask=_mask_tail(obs.token_mask))
    ctx = encode(model, obs)
    tokens, mask = ctx.probes["prefix_out"]
    x_t = np.random.default_rng(3).normal(size=(2, cfg.horizon, cfg.action_dim)).astype(np.float32)
    t = np.array([0.3, 0.9], np.float32)
    got = np.asarray(velocity(model, ctx, jnp.asarray(x_t), jnp.asarray(t)), np.float64)
    want = reference_velocity(model, np.asarray(tokens, np.float64), np.asarray(mask),
                              x_t.astype(np.float64), t.astype(np.float64))
    assert np.abs(want).max() > 1.0  # the perturbed gates and head make a non-trivial velocity
    # float32 through 3 blocks of std-0.2 weights: |error| 2.7e-4 at max |v| 4.5 (5e-7 with jax x64)
    np.testing.assert_allclose(got, want, rtol=0, atol=1.5e-4 * np.abs(want).max())


def _mask_tail(mask: np.ndarray) -> np.ndarray:
    mask = mask.copy()
    mask[1, 3:] = False  # the second sample's text tokens past the third are padding
    return mask


def test_observation_tokens_are_their_definition(trained_like):
    cfg, model = trained_like
    obs = make_obs(cfg)
    embs, mask = embed_obs(model, obs)
    img = np.asarray(model.image_encoder(jnp.asarray(obs.images)), np.float64)
    img = img + _p(model.view_embed)[None, :, None]
    want = np.concatenate([img.reshape(2, -1, cfg.width), _p(model.text_embed)[obs.tokens],
                           (np.asarray(obs.state, np.float64) @ _p(model.state_proj.kernel)
                            + _p(model.state_proj.bias))[:, None]], axis=1)
    assert embs.shape == (2, cfg.obs_len, cfg.width)
    np.testing.assert_allclose(np.asarray(embs, np.float64), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(mask)[:, -1 - cfg.max_text_tokens:-1], obs.token_mask)


@pytest.mark.slow
def test_lora_adapters_start_as_the_base_and_count_in_closed_form(trained_like):
    """Rank-r adapters on the 7 attention/MLP projections of every block: r (in + out) parameters each,
    outside the host group (so the base's checkpoint restores into the host), and at init (B = 0) the
    base's velocity bitwise."""
    cfg, base = trained_like
    r, W, F = 2, cfg.width, cfg.mlp_dim
    lcfg = cfg.replace(lora_rank=r)
    counts, base_counts = hosts.count_params(lcfg), hosts.count_params(cfg)
    assert counts["lora"] == cfg.depth * r * ((W + 3 * W) + 2 * W + 2 * W + 3 * W + 2 * W + 2 * (W + F))
    assert {k: counts[k] for k in ("expert", "host")} == {k: base_counts[k] for k in ("expert", "host")}
    lora = hosts.create_host(lcfg, seed=5)
    host_paths = [p for p, _ in nnx.to_flat_state(nnx.state(base, hosts.HOST))]
    assert [p for p, _ in nnx.to_flat_state(nnx.state(lora, hosts.HOST))] == host_paths
    nnx.update(lora, nnx.state(base, hosts.HOST))  # the base's weights, fresh adapters
    assert len(jax.tree.leaves(nnx.state(lora, hosts.LORA))) == 2 * 7 * cfg.depth
    obs = make_obs(cfg)
    x_t = jnp.asarray(np.random.default_rng(4).normal(size=(2, cfg.horizon, cfg.action_dim)), jnp.float32)
    t = jnp.asarray([0.2, 0.7], jnp.float32)
    v_base = velocity(base, encode(base, obs), x_t, t)
    v_lora = velocity(lora, encode(lora, obs), x_t, t)
    assert np.abs(np.asarray(v_base)).max() > 0.1 and np.array_equal(np.asarray(v_lora), np.asarray(v_base))


def test_fresh_dit_outputs_zero_velocity():
    cfg, model = fresh("dit_tiny_base")
    v = jitted(lambda m, obs, x, t: velocity(m, encode(m, obs), x, t), model)(
        make_obs(cfg), jnp.ones((2, cfg.horizon, cfg.action_dim)), jnp.array([0.5, 0.1]))
    assert np.all(np.asarray(v) == 0.0)  # adaLN-Zero: the zero head (and zero gates) of DiT's init


# ----------------------------------------------------------------------------- invariant on every host
# All slow (`make test-all`): the DiT compiles ~40 s, the bridged DiT and pi05 (whose velocity-level twin is
# test_pi05's) ~1-2 min each; `make test` keeps a host preset's strict invariant through the CLI (next test)
@pytest.mark.slow
@pytest.mark.parametrize("grafted", ["dit_tiny", "dit_tiny_wide", "pi05_tiny"])
def test_zero_banks_give_the_ungrafted_hosts_actions_bitwise(grafted):
    cfg, model = fresh(grafted)
    model = perturb_params(model, seed=2, std=0.05)  # trained-like weights
    base = perturb_params(fresh(grafted + "_base")[1], seed=9, std=0.05)  # other weights, then the host's
    assert_zero_banks_act_as_the_ungrafted_host(model, base, make_obs(cfg))


def assert_zero_banks_act_as_the_ungrafted_host(model, base, obs):
    """base given model's host weights: bank_off's actions are its (ungrafted) actions bitwise, graft's are
    not (the banks do reach the actions)."""
    nnx.update(base, nnx.state(model, hosts.HOST))
    key = jax.random.key(7)

    def sample(mode):
        return lambda m, o, k: hosts.sample_actions(m, o, k, num_steps=3, mode=mode)

    ungrafted = jitted(sample("graft"), base)(dataclasses.replace(obs, taps=None), key)
    bank_off = jitted(sample("bank_off"), model)(obs, key)
    graft = jitted(sample("graft"), model)(obs, key)
    np.testing.assert_array_equal(np.asarray(bank_off), np.asarray(ungrafted))
    assert np.abs(np.asarray(graft) - np.asarray(ungrafted)).max() > 1e-4


def pooled(preset: str, tap_channels: tuple[int, ...] | None = None):
    """The preset with its bank pooled 2 x 2 (the pooled_bank arm): 18 x 24 taps onto 9 x 12 = 108 cells."""
    cfg = hosts.get_preset(preset).refit(tap_channels)
    bank = dataclasses.replace(cfg.graft.bank, grid_hw=(9, 12), tap_pool=2)
    return cfg.replace(graft=dataclasses.replace(cfg.graft, bank=bank))


def test_zero_banks_of_a_pooled_bank_host_give_the_ungrafted_hosts_actions_bitwise():
    """Proposition 1 on a host whose bank pools its taps 2 x 2: with zero banks its actions are the
    ungrafted host's bitwise (trained-like weights, 18 x 24 taps in the batch), and its graft passes the
    strict check; its banks, of 108 cells, do reach the actions."""
    from graft_jax.invariant import check_invariant

    cfg = pooled("dit_tiny")
    model = perturb_params(hosts.create_host(cfg, seed=0), seed=2, std=0.05)
    base = perturb_params(fresh("dit_tiny_base")[1], seed=9, std=0.05)
    obs = make_obs(cfg)
    assert obs.taps[0].shape == (2, 3, 432, 16)
    hosts.check_batch(cfg, obs, model)
    assert_zero_banks_act_as_the_ungrafted_host(model, base, obs)
    report = check_invariant(model.graft, cfg.graft, 0)
    assert report.passed and report.drift == 0.0 and all(b.bitwise_zero for b in report.blocks)


@pytest.mark.parametrize("preset", ["dit_tiny", pytest.param("pi05_tiny", marks=pytest.mark.slow)])
def test_geometric_bias_host_keeps_the_invariant_and_reads_its_cells_geometry(preset):
    """--graft.geometric-bias (GraftOverrides) on both families: the K/V the host builds carry the cells'
    hand-relative points (bank.bank_geometry of the batch's grid depth; rolled with the banks in
    bank_shuffle; all at the hands in bank_off); with zero banks the actions are the ungrafted host's
    bitwise, while its banks reach them; the training loss is finite."""
    from graft_jax.bank import bank_geometry
    from graft_jax.geometry import resample_depth_nearest

    cfg0 = hosts.get_preset(preset)
    cfg = cfg0.replace(graft=hosts.GraftOverrides(geometric_bias=True).apply(cfg0.graft))
    assert cfg.graft.geometric_bias and cfg.graft == dataclasses.replace(cfg0.graft, geometric_bias=True)
    model = perturb_params(hosts.create_host(cfg, seed=0), seed=2, std=0.05)
    obs = make_obs(cfg)
    kv = {mode: graft_inputs(model, obs, mode, None)[0] for mode in ("graft", "bank_shuffle", "bank_off")}
    depth = resample_depth_nearest(jnp.asarray(obs.depth), cfg.graft.bank.grid_hw)
    want = bank_geometry(depth, jnp.asarray(obs.K), jnp.asarray(obs.T_cam_to_world), cfg.graft.bank)
    np.testing.assert_array_equal(np.asarray(kv["graft"].geometry.points), np.asarray(want.points))
    assert np.abs(np.asarray(want.points)).max() > 0.1 and np.all(np.asarray(kv["graft"].geometry.valid))
    np.testing.assert_array_equal(np.asarray(kv["bank_shuffle"].geometry.points),
                                  np.roll(np.asarray(want.points), 1, axis=0))
    assert np.all(np.asarray(kv["bank_off"].geometry.points) == 0.0)
    base = perturb_params(fresh(preset + "_base")[1], seed=9, std=0.05)
    assert_zero_banks_act_as_the_ungrafted_host(model, base, obs)
    acts = hosts.Actions(actions=np.random.default_rng(1).normal(size=(2, cfg.horizon, cfg.action_dim))
                         .astype(np.float32))
    train_loss = jitted(lambda m, b, k: hosts.loss_fn(m, b, k, train=True), model)
    loss, _ = train_loss((obs, acts), jax.random.key(0))
    assert np.isfinite(float(loss))


@pytest.mark.slow  # runs the shipped backbone end to end (30 s); the pooled invariant above stays fast
def test_a_pooled_bank_host_reads_the_shipped_backbones_18x24_taps():
    """hosts built with tap_pool 2 on a 9 x 12 grid take the shipped MiniRecon (its 18 x 24 grid is the
    bank's x 2): the banks it builds from the backbone are the bank of its taps, 108 cells a view; a 9 x 12
    bank without pooling is refused the same backbone by name."""
    from graft_jax.backbone import load_backbone
    from graft_jax.geometry import resample_depth_nearest

    bb = load_backbone("benchmarks/assets/minirecon_cpu")
    assert bb.grid_hw == (18, 24)
    cfg = pooled("dit_tiny", tap_channels=tuple(bb.tap_channels))
    model = hosts.create_host(cfg, seed=0, backbone=bb)
    obs = dataclasses.replace(make_obs(cfg), taps=None)
    hosts.check_batch(cfg, obs, model)
    banks = np.asarray(jitted(lambda m, o: hosts.make_banks(m, o), model)(obs))
    assert banks.shape == (2, 3, 108, cfg.graft.width)
    taps = bb.taps(jnp.asarray(obs.images))
    assert taps[0].shape == (2, 3, 432, bb.tap_channels[0])
    direct = model.graft.bank(taps, resample_depth_nearest(jnp.asarray(obs.depth), (9, 12)), obs.K,
                              obs.T_cam_to_world, model.frame(), obs.wrist_view_ids)
    # eager against jitted backbone and bank: float32 reorderings through the layer norms reach ~1e-4,
    # far below a mix-up of cells or taps (O(1) tokens)
    np.testing.assert_allclose(banks, np.asarray(direct), atol=1e-3)
    # the backbone's predicted depth comes on its 18 x 24 grid too: nearest onto the bank's, as measured depth
    pred = cfg.replace(graft=dataclasses.replace(
        cfg.graft, bank=dataclasses.replace(cfg.graft.bank, depth_source="predicted")))
    model = hosts.create_host(pred, seed=0, backbone=bb)
    depth = bb.depth(jnp.asarray(obs.images))
    assert depth.shape == (2, 3, 18, 24)
    hosts.check_batch(pred, dataclasses.replace(obs, predicted_depth=np.asarray(depth)), model)
    banks = np.asarray(jitted(lambda m, o: hosts.make_banks(m, o), model)(obs))
    direct = model.graft.bank(taps, resample_depth_nearest(depth, (9, 12)), obs.K, obs.T_cam_to_world,
                              model.frame(), obs.wrist_view_ids)
    np.testing.assert_allclose(banks, np.asarray(direct), atol=1e-3)
    unpooled = cfg.replace(graft=dataclasses.replace(
        cfg.graft, bank=dataclasses.replace(cfg.graft.bank, tap_pool=1)))
    with pytest.raises(ValueError, match=r"^backbone.grid_hw: the graft expects \(9, 12\), got \(18, 24\)"):
        hosts.create_host(unpooled, seed=0, backbone=bb)


@pytest.mark.parametrize("preset", ["dit_tiny_wide", pytest.param("dit_tiny", marks=pytest.mark.slow),
                                    pytest.param("pi05_tiny", marks=pytest.mark.slow)])
def test_invariant_cli_passes_strictly_on_each_host_preset(preset, capsys):
    from hosts.__main__ import main

    report = main(["--preset", preset, "--invariant", "--json"])
    assert report["invariant"]["passed"] and report["invariant"]["drift"] == 0.0
    assert report["invariant"]["bridges"] == (preset == "dit_tiny_wide")
    assert report["family"] == ("hosts.pi05" if preset.startswith("pi05") else "hosts.dit")


# ----------------------------------------------------------------------------- the contract
@pytest.mark.parametrize("preset", ["dit_tiny", pytest.param("dit_tiny_wide", marks=pytest.mark.slow),
                                    pytest.param("pi05_tiny", marks=pytest.mark.slow)])
def test_both_hosts_implement_the_contract_and_the_graft_sees_h_before_its_blocks(preset):
    cfg, model = fresh(preset)
    assert isinstance(model, GraftedHost)
    assert model.grafted_blocks == (2,) == tuple(range(3 - 3 // 3, 3))  # the last third of the 3 blocks
    assert cfg.graft.num_blocks == 1
    assert model.host_width == cfg.graft.host_width

    def captured(m, obs):
        kv, kappa = graft_inputs(m, obs, "graft", None)
        cap: list = []
        hosts.velocity(m, hosts.encode(m, obs), jnp.zeros((2, cfg.horizon, cfg.action_dim)),
                       jnp.array([0.5, 0.5]), kv, kappa, capture=cap)
        return cap

    cap = jitted(captured, model)(make_obs(cfg))
    assert len(cap) == len(cfg.grafted_blocks)
    for H, delta in cap:
        assert H.shape == delta.shape == (2, cfg.horizon, model.host_width)
    with pytest.raises(ValueError, match="graft.num_blocks"):
        check_host(model, dataclasses.replace(cfg.graft, num_blocks=cfg.graft.num_blocks + 1))


@pytest.mark.slow
def test_full_size_grafts_match_the_papers_table():
    fastwam, wide = hosts.get_preset("dit_fastwam"), hosts.get_preset("dit_wide_full")
    assert fastwam.grafted_blocks == tuple(range(20, 30)) == wide.grafted_blocks  # "attaches to blocks 20-29"
    c = count_params(fastwam.graft)
    assert c.bridges == 0 and c.injection == injection_formula(10, 3, 1024) == 167_772_160  # paper 168.0M
    w = count_params(wide.graft)
    assert w.bridges == bridge_formula(10, 3072, 1024) == 62_914_560  # paper: 62.9M (LingBot-VA)
    assert w.injection == c.injection and w.bank == c.bank  # the identical graft, bridged
    counts = hosts.count_params(fastwam)  # eval_shape: nothing allocated
    assert counts["graft"] == c.total and counts["total"] == counts["host"] + counts["graft"]
    assert counts["expert"] > 30 * 12 * 1024**2  # 30 blocks of qkv, out, ca q/kv/out, MLP 2 x 4d, adaLN 6d


# ----------------------------------------------------------------------------- registry and bad input
def test_registry_routes_names_configs_and_models_to_their_family():
    assert hosts.family("dit_mini") is hosts.dit and hosts.family("pi05_mini") is hosts.pi05
    assert hosts.family(hosts.PRESETS["dit_mini_base"]) is hosts.dit
    assert hosts.family_name("dit_mini_base") == "dit"
    assert hosts.family_name(hosts.PRESETS["pi05_mini"]) == "pi05"
    with pytest.raises(ValueError, match="host: unknown preset 'dit_huge'"):
        hosts.family("dit_huge")
    cfg = hosts.get_preset("dit_mini", hosts.HostOverrides(horizon=8, grafted=(3, 4, 5)))
    assert cfg.horizon == 8 and cfg.graft.num_blocks == 3
    wide = hosts.get_preset("dit_mini_wide", hosts.HostOverrides(grafted="all"))
    assert wide.graft.num_blocks == 6 and wide.graft.width == 128 and wide.graft.host_width == 256


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: hosts.PRESETS["dit_mini"].replace(num_heads=3), "num_heads"),
        (lambda: hosts.PRESETS["dit_mini"].replace(lora_rank=-1), "lora_rank"),
        (lambda: hosts.PRESETS["dit_mini"].replace(grafted=(7,)), "grafted"),
        (lambda: hosts.PRESETS["dit_mini"].replace(depth=9), "graft.num_blocks"),
        (lambda: hosts.PRESETS["dit_mini"].replace(image_hw=(70, 96)), "image_hw"),
    ],
)
def test_bad_dit_configs_name_the_field(make, field):
    with pytest.raises(ValueError, match=f"^{field}: expected"):
        make()


def test_bad_batches_are_refused_by_name_before_jit():
    cfg, model = fresh("dit_tiny")
    obs = make_obs(cfg)
    with pytest.raises(ValueError, match="state: expected shape"):
        hosts.check_batch(cfg, dataclasses.replace(obs, state=np.zeros((2, 3), np.float32)), model)
    with pytest.raises(ValueError, match="taps: a grafted host needs"):
        hosts.check_batch(cfg, dataclasses.replace(obs, taps=None), model)


@pytest.mark.slow
def test_oracle_token_is_the_fourier_encoded_offsets_projected_and_refused_without_them():
    """cfg.oracle "token" (the oracle_token ablation): one more observation token, the projection of
    fourier(clip(offset / ORACLE_SCALE)) of both end effectors (float64 reference); a batch without the
    offsets is refused by name before jit, and a family without oracle inputs refuses the override."""
    from hosts.core.model import ORACLE_BANDS, ORACLE_SCALE

    cfg = hosts.get_preset("dit_tiny_base", hosts.HostOverrides(oracle="token"))
    model = perturb_params(hosts.create_host(cfg, seed=0), seed=4, std=0.2)
    offset = np.array([[[0.1, -0.2, 0.05], [0.7, 0.0, -0.3]], [[0.0, 0.3, 0.2], [-0.1, 0.1, 0.0]]])
    obs = dataclasses.replace(make_obs(cfg), oracle_offset=offset.astype(np.float32))
    embs, mask = embed_obs(model, obs)
    assert embs.shape == (2, cfg.obs_len, cfg.width) and cfg.obs_len == fresh("dit_tiny_base")[0].obs_len + 1
    x = np.clip(offset / ORACLE_SCALE, -1, 1)[..., None]  # [b 2 3 1]; 0.7 m clips at the bound
    ang = x * (2.0 ** np.arange(ORACLE_BANDS)) * np.pi
    feats = np.concatenate([x, np.sin(ang), np.cos(ang)], -1).reshape(2, -1)
    want = feats @ _p(model.oracle_proj.kernel) + _p(model.oracle_proj.bias)
    # float32 sin/cos of angles up to 2^9 pi: ~1e-5 each, summed over 126 features
    np.testing.assert_allclose(np.asarray(embs[:, -1], np.float64), want, rtol=0, atol=2e-4)
    assert np.abs(want).max() > 1.0 and np.asarray(mask)[:, -1].all()
    with pytest.raises(ValueError, match="oracle_offset"):
        hosts.check_batch(cfg, make_obs(cfg), model)
    with pytest.raises(ValueError, match="oracle"):
        hosts.get_preset("pi05_tiny_base", hosts.HostOverrides(oracle="token"))


@pytest.mark.slow
def test_oracle_attention_host_reads_its_weights_through_the_sampler():
    """cfg.oracle "attention": hosts.bank_kv hands the observation's weights to the graft, so the sampled
    chunk depends on where they point (and the graft's own softmax no longer matters)."""
    cfg = hosts.get_preset("dit_tiny", hosts.HostOverrides(oracle="attention"))
    model = perturb_params(hosts.create_host(cfg, seed=0), seed=5, std=0.2)
    p = cfg.graft.bank.num_tokens
    one_hot = lambda j: np.eye(p, dtype=np.float32)[[j, j]]  # noqa: E731
    obs = dataclasses.replace(make_obs(cfg), oracle_attention=one_hot(0))
    kv = hosts.bank_kv(model, obs, hosts.make_banks(model, obs))
    np.testing.assert_array_equal(np.asarray(kv.primary_probs), one_hot(0))
    key = jax.random.PRNGKey(0)
    a0 = np.asarray(hosts.sample_actions(model, obs, key, num_steps=2))
    a1 = np.asarray(hosts.sample_actions(model, dataclasses.replace(obs, oracle_attention=one_hot(7)), key,
                                         num_steps=2))
    assert np.abs(a0 - a1).max() > 1e-4
    with pytest.raises(ValueError, match="oracle_attention"):
        hosts.check_batch(cfg, make_obs(cfg), model)


# slow: op-by-op through the host's loss (~20 s on 2 cores; jitted, its 4 compiles take longer); make test
# keeps the loss's closed forms (test_graft) and its target cells (test_train)
@pytest.mark.slow
@pytest.mark.parametrize("preset", ["dit_tiny", "pi05_tiny"])
def test_attention_loss_adds_minus_log_target_mass_of_every_grafted_block(preset):
    """GraftConfig.attention_loss (issue 38's attention_loss arm): the training loss is the flow loss plus
    weight x the mean over grafted blocks of -log(primary attention mass on the target cells), that mass
    recomputed in float64 from the blocks' own attention; evaluation (train=False) and a weight of 0 keep the
    flow loss alone, and a batch without target cells is refused by name."""
    from hosts.core.flow import flow_pair

    cfg0 = hosts.get_preset(preset)
    cfg = cfg0.replace(graft=dataclasses.replace(cfg0.graft, attention_loss=0.5))
    model0 = perturb_params(fresh(preset)[1], seed=6, std=0.2)  # a copy of the session's fresh host
    # the taught host's structure only (eval_shape: no second eager init), with model0's weights
    model = nnx.merge(nnx.graphdef(nnx.eval_shape(lambda: hosts.create_host(cfg, seed=0))), nnx.state(model0))
    p = cfg.graft.bank.num_tokens
    w = np.zeros((2, p), np.float32)
    w[0, [3, 4, 5]] = 1 / 3
    w[1] = 1 / p  # out of view: every cell, so no loss for this sample
    obs = dataclasses.replace(make_obs(cfg), oracle_attention=w)
    acts = hosts.Actions(actions=np.random.default_rng(1).normal(size=(2, cfg.horizon, cfg.action_dim))
                         .astype(np.float32))
    key = jax.random.PRNGKey(3)
    loss, m = hosts.loss_fn(model, (obs, acts), key, train=True)
    flow, _ = hosts.loss_fn(model0, (obs, acts), key, train=True)
    # the same draws as loss_with: the flow pair, then kappa from its key
    x_t, _, t, k_kappa = flow_pair(key, acts.actions)
    gkv, kappa = graft_inputs(model, obs, "graft", k_kappa)
    capture = []
    hosts.velocity(model, hosts.encode(model, obs), x_t, t, gkv, kappa, capture)
    masses = [np.asarray(model.graft.primary_attention(i, H, gkv), np.float64)[..., [3, 4, 5]].sum(-1)
              for i, (H, _) in enumerate(capture)]
    assert len(masses) == len(model.grafted_blocks) > 0
    want = np.mean([np.mean(-np.log(mass[0])) / 2 for mass in masses])  # sample 1's mass is 1: log 0
    np.testing.assert_allclose(float(m["attention_loss"]), want, rtol=2e-5)
    assert want > 0.5  # near log(P / 3) / 2 at this init, far from a mass near 1
    np.testing.assert_allclose(float(m["flow_loss"]), float(flow), rtol=1e-6)
    np.testing.assert_allclose(float(loss), float(flow) + 0.5 * want, rtol=2e-5)
    ev, em = hosts.loss_fn(model, (obs, acts), key, train=False)
    ev0, _ = hosts.loss_fn(model0, (obs, acts), key, train=False)
    assert "attention_loss" not in em and float(ev) == float(ev0)
    with pytest.raises(ValueError, match="oracle_attention"):
        hosts.loss_fn(model, (make_obs(cfg), acts), key, train=True)
    with pytest.raises(ValueError, match="attention_loss"):
        dataclasses.replace(cfg0.graft, attention_loss=-0.1)
