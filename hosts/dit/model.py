"""The DiT-style action expert as one NNX module (the paper's world-action-model side of the hosts).

``DiT`` holds an observation encoder (the shared per-view image encoder, a learned view embedding, an
instruction embedding table and a linear state token, then a LayerNorm), the action tokens' input
projection and position embedding, the flow-time MLP, ``depth`` DiT blocks and the adaLN-Zero final
layer; the graft (``graft``), its frame and the frozen backbone come from hosts.core.model.GraftedPolicy,
under the same names as the pi05 host's. Each block (Peebles & Xie 2023, "Scalable Diffusion Models with
Transformers", adaLN-Zero; cross-attention as PixArt-alpha's):

    shift1, scale1, gate1, shift2, scale2, gate2 = W_ada silu(c)          (W_ada zero-initialised)
    x = x + gate1 * SelfAttn(LN(x) (1 + scale1) + shift1)                   (action tokens, bidirectional)
    x = x + CrossAttn(LN(x), observation tokens)
    x = x + gate2 * MLP(LN(x) (1 + scale2) + shift2)

with c = swish(W2 swish(W1 sincos(t))) (the pi05 host's time MLP). The zero-initialised adaLN and final
projection make a fresh DiT output v = 0. The computation lives in hosts/dit/flow.py. Imports nothing of
benchmarks.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import nnx

from hosts.core import model as core
from hosts.core.encoders import ImageEncoder
from hosts.core.layers import attend
from hosts.core.model import GraftedPolicy
from hosts.dit.config import DiTConfig


class DiTBlock(nnx.Module):
    """One adaLN-Zero block with self-attention over the action tokens and cross-attention to the
    observation tokens; its cross-attention K/V are projected once per observation (``obs_kv``)."""

    def __init__(self, cfg: DiTConfig, *, rngs: nnx.Rngs, dtype, param_dtype):
        W, F = cfg.width, cfg.mlp_dim
        kw = dict(rngs=rngs, dtype=dtype, param_dtype=param_dtype)
        zeros = nnx.initializers.zeros
        self.heads = cfg.num_heads
        self.attention = cfg.attention  # a static str: which kernel attend uses
        # LoRA (cfg.lora_rank > 0) on the attention and MLP projections, as openpi's gemma puts it on the
        # attention and FFN einsums: nnx.LoRALinear keeps the kernel/bias paths of nnx.Linear (the base's
        # checkpoint restores into it) and adds lora.lora_a/lora_b (nnx.LoRAParam, B = 0: the base at init)
        proj = (functools.partial(nnx.LoRALinear, lora_rank=cfg.lora_rank, lora_param_dtype=param_dtype)
                if cfg.lora_rank else nnx.Linear)
        self.ada = nnx.Linear(W, 6 * W, kernel_init=zeros, bias_init=zeros, **kw)
        self.norm1 = nnx.LayerNorm(W, use_bias=False, use_scale=False, epsilon=1e-6, **kw)
        self.qkv = proj(W, 3 * W, **kw)
        self.attn_out = proj(W, W, **kw)
        self.norm_ca = nnx.LayerNorm(W, epsilon=1e-6, **kw)
        self.ca_q = proj(W, W, **kw)
        self.ca_kv = proj(W, 2 * W, **kw)
        self.ca_out = proj(W, W, **kw)
        self.norm2 = nnx.LayerNorm(W, use_bias=False, use_scale=False, epsilon=1e-6, **kw)
        self.mlp_in = proj(W, F, **kw)
        self.mlp_out = proj(F, W, **kw)

    def obs_kv(self, obs_tokens: jax.Array) -> tuple[jax.Array, jax.Array]:
        k, v = jnp.split(self.ca_kv(obs_tokens), 2, axis=-1)
        return self._heads(k), self._heads(v)

    def __call__(self, x, cond, kv, obs_mask):
        b, t, _ = x.shape
        s1, c1, g1, s2, c2, g2 = jnp.split(self.ada(jax.nn.silu(cond))[:, None, :], 6, axis=-1)
        h = self.norm1(x) * (1 + c1) + s1
        q, k, v = (self._heads(a) for a in jnp.split(self.qkv(h), 3, axis=-1))
        full = jnp.ones((b, t, t), bool)
        hd = q.shape[-1]
        x = x + g1 * self.attn_out(attend(q * hd**-0.5, k, v, full, self.attention).reshape(b, t, -1))
        q = self._heads(self.ca_q(self.norm_ca(x)))
        mask = jnp.broadcast_to(obs_mask[:, None, :], (b, t, obs_mask.shape[1]))
        x = x + self.ca_out(attend(q * hd**-0.5, *kv, mask, self.attention).reshape(b, t, -1))
        h = self.norm2(x) * (1 + c2) + s2
        return x + g2 * self.mlp_out(jax.nn.gelu(self.mlp_in(h), approximate=True))

    def _heads(self, x):
        return x.reshape(*x.shape[:-1], self.heads, x.shape[-1] // self.heads)


class DiT(GraftedPolicy):
    """DiT-style flow-matching action expert (+ graft). See hosts/dit/__init__.py for the API."""

    def __init__(
        self,
        cfg: DiTConfig,
        *,
        rngs: nnx.Rngs,
        backbone=None,
        frame=None,
        dtype=jnp.float32,
        param_dtype=jnp.float32,
    ):
        self.cfg, self.dtype = cfg, dtype
        W = cfg.width
        kw = dict(rngs=rngs, dtype=dtype, param_dtype=param_dtype)
        normal = nnx.initializers.normal
        self.image_encoder = ImageEncoder(cfg.image, cfg.image_hw, W, **kw)
        self.view_embed = nnx.Param(normal(0.02)(rngs.params(), (cfg.num_views, W), param_dtype))
        self.text_embed = nnx.Param(normal(0.02)(rngs.params(), (cfg.vocab_size, W), param_dtype))
        self.state_proj = nnx.Linear(cfg.state_dim, W, **kw)
        self.obs_norm = nnx.LayerNorm(W, epsilon=1e-6, **kw)
        if cfg.oracle == "token":  # the oracle ablation's privileged token (new weights over a base)
            self.oracle_proj = nnx.Linear(core.oracle_feature_dim(), W, **kw)
        self.action_in_proj = nnx.Linear(cfg.action_dim, W, **kw)
        self.action_pos = nnx.Param(normal(0.02)(rngs.params(), (cfg.horizon, W), param_dtype))
        self.time_mlp_in = nnx.Linear(W, W, **kw)
        self.time_mlp_out = nnx.Linear(W, W, **kw)
        self.blocks = nnx.List([DiTBlock(cfg, **kw) for _ in range(cfg.depth)])
        zeros = nnx.initializers.zeros
        self.final_ada = nnx.Linear(W, 2 * W, kernel_init=zeros, bias_init=zeros, **kw)
        self.final_norm = nnx.LayerNorm(W, use_bias=False, use_scale=False, epsilon=1e-6, **kw)
        self.action_out_proj = nnx.Linear(W, cfg.action_dim, kernel_init=zeros, **kw)
        self.attach_graft(cfg, backbone=backbone, frame=frame, **kw)


# The one construction of fresh weights (hosts.core.model), bound to this family's module class.
init_split = functools.partial(core.init_split, DiT)
create_host = functools.partial(core.create_host, DiT)


def count_params(cfg: DiTConfig) -> dict[str, int]:
    """Parameter counts by building the module abstractly (jax.eval_shape; nothing is allocated).

    expert = the DiT blocks and the adaLN-Zero final layer; heads = action in/out projections, action
    position embedding and time MLP; obs_encoder = image encoder, view/instruction embeddings, state token
    and its norm; host = expert + heads + obs_encoder; graft = bank builder + injection blocks (+ bridges);
    lora = the blocks' adapters (kept out of expert); total = host + graft + lora.
    """
    m = nnx.eval_shape(lambda: DiT(cfg, rngs=nnx.Rngs(0)))

    def n(*mods) -> int:
        return int(sum(x.size for mod in mods for x in jax.tree.leaves(nnx.state(mod, nnx.Param))))

    out = {
        "expert": n(m.blocks, m.final_ada, m.final_norm),
        "heads": n(m.action_in_proj, m.time_mlp_in, m.time_mlp_out, m.action_out_proj)
        + int(m.action_pos.size),
        "obs_encoder": n(m.image_encoder, m.state_proj, m.obs_norm)
        + int(m.view_embed.size + m.text_embed.size),
        "graft": n(m.graft) if m.graft is not None else 0,
        "lora": int(sum(x.size for x in jax.tree.leaves(nnx.state(m, core.LORA)))),
    }
    out["expert"] -= out["lora"]  # nnx.LoRAParam is a Param: keep the adapters out of the expert count
    out["host"] = out["expert"] + out["heads"] + out["obs_encoder"]
    out["total"] = out["host"] + out["graft"] + out["lora"]
    return out
