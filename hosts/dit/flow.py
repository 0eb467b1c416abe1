"""Flow matching on the DiT host: observation encoding, velocity, loss and Euler sampling.

The same contract as hosts.pi05.flow (loss_fn, sample_actions, encode, velocity; hosts.core.flow does
the flow matching and the graft plumbing): the observation is encoded once (tokens, their mask and every
block's cross-attention K/V), then each denoising step runs the DiT blocks on the action tokens, with
``H <- H + kappa * Delta_i`` before every grafted block (hosts.core.flow.graft_at). Imports nothing of
benchmarks.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from hosts.core.encoders import image_token_mask
from hosts.core.flow import Mode, graft_at, loss_with, sample_with
from hosts.core.layers import posemb_sincos
from hosts.core.model import Actions, ObsContext, Observation, oracle_features
from hosts.dit.model import DiT


def loss_fn(
    model: DiT, batch: tuple[Observation, Actions], key: Array, train: bool = True, mode: Mode = "graft"
) -> tuple[Float[Array, ""], dict]:
    """openpi's flow-matching loss (hosts.core.flow.loss_with) on the DiT's velocity."""
    return loss_with(encode, velocity, model, batch, key, train, mode)


def sample_actions(
    model: DiT, obs: Observation, key: Array, num_steps: int | None = None, mode: Mode = "graft"
) -> Float[Array, "b horizon a"]:
    """Euler from t = 1 (noise) to 0 (data), the observation and bank K/V encoded once; key: one raw key
    [2], or one per sample [b 2] (hosts.core.flow.draw_noise)."""
    return sample_with(encode, velocity, model, obs, key, num_steps, mode)


def embed_obs(model: DiT, obs: Observation) -> tuple[Float[Array, "b s w"], Bool[Array, "b s"]]:
    """[image tokens of each view + its view embedding | instruction tokens | one state token | the oracle
    token, with cfg.oracle "token"], before the norm."""
    cfg, dt = model.cfg, model.dtype
    b, v = obs.images.shape[:2]
    img = model.image_encoder(obs.images.astype(dt)) + model.view_embed[...].astype(dt)[None, :, None, :]
    img = img.reshape(b, v * img.shape[2], img.shape[3])
    txt = model.text_embed[...][obs.tokens].astype(dt)
    state = model.state_proj(obs.state.astype(dt))[:, None, :]
    parts = [img, txt, state]
    if cfg.oracle == "token":
        parts.append(model.oracle_proj(oracle_features(obs.oracle_offset).astype(dt))[:, None, :])
    mask = jnp.concatenate(
        [image_token_mask(obs.image_masks, cfg.image_tokens), obs.token_mask,
         jnp.ones((b, len(parts) - 2), bool)], axis=1
    )
    return jnp.concatenate(parts, axis=1), mask


def encode(model: DiT, obs: Observation) -> ObsContext:
    """The per-observation part (hosts' common API): every block's cross-attention K/V of the normed
    observation tokens and their mask; probes: the normed tokens ("prefix_out", what the blocks attend
    to) and the raw embeddings ("prefix_embed")."""
    embs, mask = embed_obs(model, obs)
    tokens = model.obs_norm(embs)
    kvs = tuple(blk.obs_kv(tokens) for blk in model.blocks)
    return ObsContext(cache=(kvs, mask), probes={"prefix_out": (tokens, mask), "prefix_embed": (embs, mask)})


def velocity(
    model: DiT,
    ctx: ObsContext,
    x_t: Float[Array, "b h a"],
    t: Float[Array, " b"],
    graft_kv=None,
    kappa=None,
    capture: list | None = None,
) -> Float[Array, "b h a"]:
    """One denoising step (hosts' common API): v(x_t, t | observation), the graft before grafted blocks.

    capture: a list that receives (H, Delta) of every grafted block in order (hosts.core.flow.graft_at).
    """
    kvs, mask = ctx.cache
    dt = model.dtype
    emb = posemb_sincos(t, model.cfg.width).astype(dt)
    cond = jax.nn.swish(model.time_mlp_out(jax.nn.swish(model.time_mlp_in(emb))))
    x = model.action_in_proj(x_t.astype(dt)) + model.action_pos[...].astype(dt)[None]
    for layer, blk in enumerate(model.blocks):
        x = graft_at(model, layer, x, graft_kv, kappa, capture)
        x = blk(x, cond, kvs[layer], mask)
    shift, scale = jnp.split(model.final_ada(jax.nn.silu(cond))[:, None, :], 2, axis=-1)
    return model.action_out_proj(model.final_norm(x) * (1 + scale) + shift)
