"""The pi0.5-like host as one NNX module (its pytrees, partitions and batch check are hosts.core.model's).

``Pi05`` holds openpi's parameters (``trunk`` = expert 0 / PaliGemma LLM, ``expert`` = expert 1 / action
expert, ``action_in_proj``, ``time_mlp_in``, ``time_mlp_out``, ``action_out_proj``), the prefix encoders
(``image_encoder``, ``input_embedding``), the graft (``graft``, a graft_jax ``Graft``, or None), the
workspace frame of the bank (``frame_*``, fitted on the training split) and optionally a frozen
``backbone``. The computation lives in hosts/pi05/flow.py. Imports nothing of benchmarks.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import nnx

from hosts.core import model as core
from hosts.core.encoders import MIN_VOCAB, ImageEncoder
from hosts.core.model import (  # noqa: F401  (the pi05 API re-exports the shared pytrees and partitions)
    BACKBONE,
    GRAFT,
    HOST,
    LORA,
    Actions,
    GraftedPolicy,
    Observation,
    check_batch,
)
from hosts.pi05.config import HostConfig
from hosts.pi05.gemma import Expert


class Pi05(GraftedPolicy):
    """pi0.5-like policy: prefix trunk + action expert (+ graft). See hosts/pi05/__init__.py for the API."""

    def __init__(
        self,
        cfg: HostConfig,
        *,
        rngs: nnx.Rngs,
        backbone=None,
        frame=None,
        dtype=jnp.float32,
        param_dtype=jnp.float32,
    ):
        if cfg.vocab_size < MIN_VOCAB:
            raise ValueError(f"vocab_size={cfg.vocab_size} must be >= {MIN_VOCAB} (words + 256 state bins)")
        self.cfg, self.dtype = cfg, dtype
        kw = dict(rngs=rngs, dtype=dtype, param_dtype=param_dtype)
        D, Dt = cfg.expert.width, cfg.trunk.width
        self.trunk = Expert(cfg.trunk, adaptive=False, **kw)
        self.expert = Expert(cfg.expert, adaptive=True, lora_rank=cfg.lora_rank, **kw)
        self.action_in_proj = nnx.Linear(cfg.action_dim, D, **kw)
        self.time_mlp_in = nnx.Linear(D, D, **kw)
        self.time_mlp_out = nnx.Linear(D, D, **kw)
        self.action_out_proj = nnx.Linear(D, cfg.action_dim, **kw)
        self.image_encoder = ImageEncoder(cfg.image, cfg.image_hw, Dt, **kw)
        self.input_embedding = nnx.Param(  # openpi's Embedder table; rows scaled by sqrt(width) on lookup
            (0.02 * nnx.initializers.normal(1.0)(rngs.params(), (cfg.vocab_size, Dt))).astype(param_dtype)
        )
        self.attach_graft(cfg, backbone=backbone, frame=frame, **kw)


# The one construction of fresh weights (hosts.core.model), bound to this family's module class.
init_split = functools.partial(core.init_split, Pi05)
create_host = functools.partial(core.create_host, Pi05)

OPENPI_EXPERT = 427.9e6  # openpi's pi0.5 action expert with adaptive norms (issue 3)
OPENPI_TOTAL = 3.35e9  # openpi's pi0.5 (SigLIP So400m + Gemma-2B + Gemma-300M expert)


def count_params(cfg: HostConfig) -> dict[str, int]:
    """Parameter counts by building the module abstractly (jax.eval_shape; nothing is allocated).

    expert = the action-expert Gemma stack with its adaRMS norms (openpi's 427.9M); heads =
    action_in/out projections + time MLP; trunk = Gemma trunk stack + token embedding table;
    image_encoder = the SigLIP stand-in; host = expert + heads + trunk + image_encoder;
    graft = bank builder + injection blocks; lora = adapters; total = host + graft + lora.
    """
    m = nnx.eval_shape(lambda: Pi05(cfg, rngs=nnx.Rngs(0)))

    def n(*mods) -> int:
        return int(sum(x.size for mod in mods for x in jax.tree.leaves(nnx.state(mod, nnx.Param))))

    heads = (m.action_in_proj, m.time_mlp_in, m.time_mlp_out, m.action_out_proj)
    out = {
        "expert": n(m.expert),
        "heads": n(*heads),
        "trunk": n(m.trunk) + int(m.input_embedding.size),
        "embedding": int(m.input_embedding.size),
        "image_encoder": n(m.image_encoder),
        "graft": n(m.graft) if m.graft is not None else 0,
    }
    out["lora"] = int(sum(x.size for x in jax.tree.leaves(nnx.state(m, LORA))))
    out["expert"] -= out["lora"]  # nnx.LoRAParam is a Param: keep adapters out of the expert count
    out["host"] = out["expert"] + out["heads"] + out["trunk"] + out["image_encoder"]
    out["total"] = out["host"] + out["graft"] + out["lora"]
    return out
