"""pi0.5 flow matching on the host: prefix embedding, joint/cached velocity, loss and Euler sampling.

Mirrors openpi's ``Pi0`` with ``pi05=True`` (``embed_prefix``, ``embed_suffix``, ``compute_loss``,
``sample_actions``); the functions taking prefix embeddings (``joint_velocity``, ``prefix_cache``,
``cached_velocity``, ``sample_from_prefix``) bypass the image encoder and text embedder, as the
openpi reference data does. The graft enters through ``graft_kv`` (bank K/V, computed once per
observation) and ``kappa`` (whole-graft dropout, one per sample): before every grafted block i the
action states get ``H <- H + kappa * graft.delta(i, H, graft_kv)``. Imports nothing of benchmarks.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from graft_jax.backbone import frozen_depth, frozen_taps
from graft_jax.geometry import resample_depth_nearest
from graft_jax.graft import draw_kappa, zero_banks
from hosts.pi05.encoders import image_token_mask, state_tokens
from hosts.pi05.gemma import forward, make_attn_mask
from hosts.pi05.model import Actions, Observation, Pi05

Mode = Literal["graft", "bank_off", "bank_shuffle", "base"]
MODES = ("graft", "bank_off", "bank_shuffle", "base")


def loss_fn(
    model: Pi05, batch: tuple[Observation, Actions], key: Array, train: bool = True, mode: Mode = "graft"
) -> tuple[Float[Array, ""], dict]:
    """openpi's flow-matching loss: t ~ Beta(1.5,1)*0.999+0.001, x_t = t eps + (1-t) A, MSE to eps - A."""
    obs, actions = batch
    A = actions.actions
    _check_mode(model, mode)
    k_noise, k_time, k_kappa = jax.random.split(key, 3)
    noise = jax.random.normal(k_noise, A.shape, A.dtype)
    t = jax.random.beta(k_time, 1.5, 1.0, (A.shape[0],)) * 0.999 + 0.001
    x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * A
    u_t = noise - A
    embs, mask = embed_prefix(model, obs)
    gkv, kappa = graft_inputs(model, obs, mode, k_kappa if train else None)
    v_t, _, _ = joint_velocity(model, embs, mask, x_t, t, gkv, kappa)
    per_token = jnp.mean(jnp.square(v_t.astype(jnp.float32) - u_t), axis=-1)
    loss = jnp.mean(per_token)
    metrics = {"loss": loss, "kappa": jnp.mean(kappa) if kappa is not None else jnp.zeros(())}
    return loss, metrics


def sample_actions(
    model: Pi05, obs: Observation, key: Array, num_steps: int | None = None, mode: Mode = "graft"
) -> Float[Array, "b horizon a"]:
    """Euler from t = 1 (noise) to 0 (data); prefix K/V and bank K/V computed once before the lax loop.

    key: one raw key [2] for the whole batch, or one per sample [b 2]: then sample i's noise is
    normal(key[i], (horizon, action_dim)) whatever the batch holds (a server batching requests needs that).
    """
    _check_mode(model, mode)
    cfg = model.cfg
    b = obs.images.shape[0]
    if key.ndim == 2:
        if key.shape[0] != b:
            raise ValueError(f"key: expected one key [2] or one per sample [{b}, 2], got {key.shape}")
        noise = jax.vmap(lambda k: jax.random.normal(k, (cfg.horizon, cfg.action_dim), jnp.float32))(key)
    else:
        noise = jax.random.normal(key, (b, cfg.horizon, cfg.action_dim), jnp.float32)
    embs, mask = embed_prefix(model, obs)
    gkv, kappa = graft_inputs(model, obs, mode, None)
    return sample_from_prefix(model, embs, mask, noise, num_steps or cfg.num_steps, gkv, kappa)


def embed_prefix(model: Pi05, obs: Observation) -> tuple[Float[Array, "b s d"], Bool[Array, "b s"]]:
    """[image tokens of each view | instruction tokens * sqrt(D) | state-bin tokens * sqrt(D)]."""
    cfg = model.cfg
    b, v = obs.images.shape[:2]
    img = model.image_encoder(obs.images.astype(model.dtype))  # [b v p d]
    img = img.reshape(b, v * img.shape[2], img.shape[3])
    ids = jnp.concatenate([obs.tokens, state_tokens(obs.state)], axis=1)
    table = model.input_embedding[...]
    txt = table[ids].astype(model.dtype) * jnp.sqrt(cfg.trunk.width).astype(model.dtype)
    mask = jnp.concatenate(
        [
            image_token_mask(obs.image_masks, cfg.image_tokens),
            obs.token_mask,
            jnp.ones(obs.state.shape, bool),
        ],
        axis=1,
    )
    return jnp.concatenate([img, txt], axis=1), mask


def embed_suffix(model: Pi05, x_t: Float[Array, "b h a"], t: Float[Array, " b"]):
    """pi0.5 suffix: tokens = action_in_proj(x_t); cond = swish(W2 swish(W1 sincos(t))); no time in tokens."""
    tokens = model.action_in_proj(x_t.astype(model.dtype))
    emb = posemb_sincos(t, model.cfg.expert.width).astype(model.dtype)
    cond = jax.nn.swish(model.time_mlp_out(jax.nn.swish(model.time_mlp_in(emb))))
    return tokens, cond


def posemb_sincos(t: Float[Array, " b"], dim: int, min_period: float = 4e-3, max_period: float = 4.0):
    """openpi's sincos embedding; arg = t * ((1/period) * 2pi) in this order (README)."""
    fraction = jnp.linspace(0.0, 1.0, dim // 2)
    period = min_period * (max_period / min_period) ** fraction
    arg = jnp.einsum("i,j->ij", t, 1.0 / period * 2 * jnp.pi, precision=jax.lax.Precision.HIGHEST)
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


def joint_velocity(
    model: Pi05,
    prefix_embs: Float[Array, "b s d"],
    prefix_mask: Bool[Array, "b s"],
    x_t: Float[Array, "b h a"],
    t: Float[Array, " b"],
    graft_kv=None,
    kappa=None,
    capture: list | None = None,
):
    """One joint pass over [prefix | suffix] (as compute_loss): (v_t, prefix_out, suffix_out).

    capture: a list that receives (H, Delta) of every grafted block in order (see _graft_hook).
    """
    tokens, cond = embed_suffix(model, x_t, t)
    h = tokens.shape[1]
    input_mask = jnp.concatenate([prefix_mask, jnp.ones(tokens.shape[:2], bool)], axis=1)
    ar = jnp.concatenate([jnp.zeros(prefix_mask.shape[1], bool), _suffix_ar(h)])
    positions = jnp.cumsum(input_mask, axis=1) - 1
    (p_out, s_out), _ = forward(
        [model.trunk, model.expert],
        [prefix_embs.astype(model.dtype), tokens],
        make_attn_mask(input_mask, ar),
        positions,
        [None, cond],
        hook=_graft_hook(model, graft_kv, kappa, capture),
    )
    return model.action_out_proj(s_out[:, -h:]), p_out, s_out


def prefix_cache(model: Pi05, prefix_embs: Float[Array, "b s d"], prefix_mask: Bool[Array, "b s"]):
    """Prefix-only pass: (K/V cache [L b s K Hd] after RoPE, prefix_out). The suffix cannot change it."""
    mask = make_attn_mask(prefix_mask, jnp.zeros(prefix_mask.shape[1], bool))
    positions = jnp.cumsum(prefix_mask, axis=1) - 1
    (p_out, _), kv = forward(
        [model.trunk, model.expert], [prefix_embs.astype(model.dtype), None], mask, positions, [None, None]
    )
    return kv, p_out


def cached_velocity(
    model: Pi05,
    kv_cache,
    prefix_mask: Bool[Array, "b s"],
    x_t: Float[Array, "b h a"],
    t: Float[Array, " b"],
    graft_kv=None,
    kappa=None,
    capture: list | None = None,
):
    """One suffix step on the cached prefix K/V (as sample_actions' step): (v_t, suffix_out).

    capture: a list that receives (H, Delta) of every grafted block in order (see _graft_hook).
    """
    tokens, cond = embed_suffix(model, x_t, t)
    b, h = tokens.shape[:2]
    suffix_mask = jnp.ones((b, h), bool)
    full = jnp.concatenate(
        [
            jnp.broadcast_to(prefix_mask[:, None, :], (b, h, prefix_mask.shape[1])),
            make_attn_mask(suffix_mask, _suffix_ar(h)),
        ],
        axis=2,
    )
    positions = jnp.sum(prefix_mask, axis=-1)[:, None] + jnp.cumsum(suffix_mask, axis=-1) - 1
    (_, s_out), _ = forward(
        [model.trunk, model.expert],
        [None, tokens],
        full,
        positions,
        [None, cond],
        kv_cache=kv_cache,
        hook=_graft_hook(model, graft_kv, kappa, capture),
    )
    return model.action_out_proj(s_out[:, -h:]), s_out


def sample_from_prefix(
    model: Pi05,
    prefix_embs: Float[Array, "b s d"],
    prefix_mask: Bool[Array, "b s"],
    noise: Float[Array, "b h a"],
    num_steps: int,
    graft_kv=None,
    kappa=None,
):
    """openpi's Euler loop: dt = -1/n, x <- x + dt v(x, t) while t >= -dt/2, prefix K/V cached once."""
    kv, _ = prefix_cache(model, prefix_embs, prefix_mask)
    dt = -1.0 / num_steps
    b = noise.shape[0]

    def step(carry):
        x, t = carry
        v, _ = cached_velocity(model, kv, prefix_mask, x, jnp.broadcast_to(t, (b,)), graft_kv, kappa)
        return x + dt * v.astype(x.dtype), t + dt

    x0, _ = jax.lax.while_loop(lambda c: c[1] >= -dt / 2, step, (noise, jnp.asarray(1.0, jnp.float32)))
    return x0


def make_banks(model: Pi05, obs: Observation, mode: Mode = "graft") -> Float[Array, "b v p d"]:
    """Banks of a batch: built from stop-gradient taps and grid depth; zero (bank_off) or rolled by one
    sample across the batch (bank_shuffle, so every sample reads another sample's banks)."""
    gcfg = model.cfg.graft
    b = obs.images.shape[0]
    if mode == "bank_off":
        return zero_banks(gcfg, b).astype(model.dtype)
    if obs.taps is not None:
        taps = tuple(jax.lax.stop_gradient(x) for x in obs.taps)
    elif model.backbone is not None:
        taps = frozen_taps(model.backbone, obs.images)
    else:
        raise ValueError("a grafted host needs obs.taps or a backbone")
    grid = gcfg.bank.grid_hw
    if gcfg.bank.depth_source == "predicted":  # the backbone's own metric depth, already on the grid
        if model.backbone is None:
            raise ValueError("depth_source: 'predicted' needs a backbone with depth(images); got none")
        depth = frozen_depth(model.backbone, obs.images)
    elif obs.depth.shape[-2:] == grid:
        depth = obs.depth
    else:
        depth = resample_depth_nearest(obs.depth, grid)
    banks = model.graft.bank(taps, depth, obs.K, obs.T_cam_to_world, model.frame(), obs.wrist_view_ids)
    return jnp.roll(banks, 1, axis=0) if mode == "bank_shuffle" else banks


def graft_inputs(model: Pi05, obs: Observation, mode: Mode, kappa_key: Array | None):
    """(bank K/V, kappa) of a batch; (None, None) for the base host. kappa: draw_kappa in training, else 1."""
    if model.graft is None or mode == "base":
        return None, None

    b = obs.images.shape[0]
    kv = model.graft.bank_kv(make_banks(model, obs, mode))
    kappa = (
        jnp.ones((b,), jnp.float32) if kappa_key is None else draw_kappa(kappa_key, b, model.cfg.graft.p_drop)
    )
    return kv, kappa


def _graft_hook(model: Pi05, graft_kv, kappa, capture: list | None = None):
    """H <- H + kappa * Delta_i before grafted block layer (only on the action states, expert 1).

    capture (diagnostics): (H, Delta_i) of each grafted block is appended, H the action states before
    the block and Delta_i before kappa; traced arrays, so return them from the same jit trace.
    """
    if graft_kv is None:
        return None
    blocks = model.cfg.grafted_blocks

    def hook(layer: int, xs: list) -> list:
        if layer in blocks and xs[1] is not None:
            H = xs[1]
            d = model.graft.delta(blocks.index(layer), H, graft_kv)
            if capture is not None:
                capture.append((H, d))
            xs = [xs[0], H + kappa[:, None, None].astype(H.dtype) * d.astype(H.dtype)]
        return xs

    return hook


def _suffix_ar(h: int) -> Bool[Array, " h"]:
    return jnp.arange(h) == 0  # [True, False x (h-1)]: suffix sees the prefix and itself


def _check_mode(model: Pi05, mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode in ("bank_off", "bank_shuffle") and model.graft is None:
        raise ValueError(f"mode={mode!r} needs a grafted host (cfg.graft is None)")
