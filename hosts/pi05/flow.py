"""pi0.5 flow matching on the host: prefix embedding, joint/cached velocity, loss and Euler sampling.

Mirrors openpi's ``Pi0`` with ``pi05=True`` (``embed_prefix``, ``embed_suffix``, ``compute_loss``,
``sample_actions``); the functions taking prefix embeddings (``joint_velocity``, ``prefix_cache``,
``cached_velocity``, ``sample_from_prefix``) bypass the image encoder and text embedder, as the
openpi reference data does. The graft enters through ``graft_kv`` (bank K/V, computed once per
observation) and ``kappa`` (whole-graft dropout, one per sample): before every grafted block i the
action states get ``H <- H + kappa * graft.delta(i, H, graft_kv)``. Imports nothing of benchmarks.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from hosts.core.encoders import image_token_mask, state_tokens
from hosts.core.flow import (  # noqa: F401  (re-exported: the pi05 API keeps these names)
    MODES,
    Mode,
    attention_capture,
    check_mode,
    draw_noise,
    euler,
    flow_loss,
    flow_pair,
    graft_at,
    graft_inputs,
    make_banks,
    sample_with,
    with_attention_loss,
)
from hosts.core.layers import posemb_sincos
from hosts.core.model import Actions, ObsContext, Observation
from hosts.pi05.gemma import forward, make_attn_mask
from hosts.pi05.model import Pi05


def loss_fn(
    model: Pi05, batch: tuple[Observation, Actions], key: Array, train: bool = True, mode: Mode = "graft"
) -> tuple[Float[Array, ""], dict]:
    """openpi's flow-matching loss: t ~ Beta(1.5,1)*0.999+0.001, x_t = t eps + (1-t) A, MSE to eps - A."""
    obs, actions = batch
    x_t, u_t, t, k_kappa = flow_pair(key, actions.actions)
    embs, mask = embed_prefix(model, obs)
    gkv, kappa = graft_inputs(model, obs, mode, k_kappa if train else None)
    capture = attention_capture(model, gkv, train)
    v_t, _, _ = joint_velocity(model, embs, mask, x_t, t, gkv, kappa, capture)
    return with_attention_loss(model, obs, gkv, kappa, capture, flow_loss(v_t, u_t))


def sample_actions(
    model: Pi05, obs: Observation, key: Array, num_steps: int | None = None, mode: Mode = "graft"
) -> Float[Array, "b horizon a"]:
    """Euler from t = 1 (noise) to 0 (data); prefix K/V and bank K/V computed once before the lax loop.

    key: one raw key [2] for the whole batch, or one per sample [b 2]: then sample i's noise is
    normal(key[i], (horizon, action_dim)) whatever the batch holds (a server batching requests needs that).
    """
    return sample_with(encode, velocity, model, obs, key, num_steps, mode)


def encode(model: Pi05, obs: Observation) -> ObsContext:
    """The per-observation part of sampling (hosts' common API): the prefix K/V and mask, and the
    prefix tokens a linear probe reads (trunk outputs, raw embeddings)."""
    embs, mask = embed_prefix(model, obs)
    kv, p_out = prefix_cache(model, embs, mask)
    return ObsContext(cache=(kv, mask), probes={"prefix_out": (p_out, mask), "prefix_embed": (embs, mask)})


def velocity(model: Pi05, ctx: ObsContext, x_t, t, graft_kv=None, kappa=None, capture: list | None = None):
    """One denoising step's velocity on an encoded observation (hosts' common API): cached_velocity."""
    kv, mask = ctx.cache
    return cached_velocity(model, kv, mask, x_t, t, graft_kv, kappa, capture)[0]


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
        attention=model.cfg.attention,
    )
    return model.action_out_proj(s_out[:, -h:]), p_out, s_out


def prefix_cache(model: Pi05, prefix_embs: Float[Array, "b s d"], prefix_mask: Bool[Array, "b s"]):
    """Prefix-only pass: (K/V cache [L b s K Hd] after RoPE, prefix_out). The suffix cannot change it."""
    mask = make_attn_mask(prefix_mask, jnp.zeros(prefix_mask.shape[1], bool))
    positions = jnp.cumsum(prefix_mask, axis=1) - 1
    (p_out, _), kv = forward(
        [model.trunk, model.expert], [prefix_embs.astype(model.dtype), None], mask, positions, [None, None],
        attention=model.cfg.attention,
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
        attention=model.cfg.attention,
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
    def v(x, t):
        return cached_velocity(model, kv, prefix_mask, x, t, graft_kv, kappa)[0]

    return euler(v, noise, num_steps)


def _graft_hook(model: Pi05, graft_kv, kappa, capture: list | None = None):
    """H <- H + kappa * Delta_i before grafted block layer (only on the action states, expert 1)."""
    if graft_kv is None:
        return None

    def hook(layer: int, xs: list) -> list:
        if xs[1] is None:
            return xs
        return [xs[0], graft_at(model, layer, xs[1], graft_kv, kappa, capture)]

    return hook


def _suffix_ar(h: int) -> Bool[Array, " h"]:
    return jnp.arange(h) == 0  # [True, False x (h-1)]: suffix sees the prefix and itself
