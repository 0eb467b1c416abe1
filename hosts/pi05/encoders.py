"""Prefix encoders of the pi0.5-like host: a per-view image encoder and the instruction/state tokeniser.

The image encoder is a SigLIP stand-in (patchify, learned position embedding, pre-LN transformer,
final LayerNorm, projection to the trunk width), applied to every view with shared weights, as
openpi applies one SigLIP to each camera. Tokenisation (numpy, outside jit):

* instruction: lower-cased, split on anything that is not a letter or digit, each word mapped to
  its index in ``WORDS`` (offset by the 2 specials: 0 = pad, 1 = unknown word), truncated/padded to
  ``max_text_tokens`` with a boolean mask;
* state (pi0.5 discrete state): every dimension, already normalised to [-1, 1], goes to one of 256
  bins, ``np.digitize(s, linspace(-1, 1, 257)[:-1]) - 1`` as openpi, and becomes token
  ``STATE_OFFSET + bin``. The host does this inside jit (``state_tokens``), so batches carry floats.

Imports nothing of graft_jax or benchmarks.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Bool, Float, Int

from hosts.pi05.config import ImageEncoderConfig

WORDS = tuple(dict.fromkeys((  # the fixed word list of the benchmark instructions; anything else is token 1 (unknown)
    "a an the to of on in into onto at by with and then next beside near left right front behind "
    "above below top bottom of from is it its place put move pick lift stack push reach grasp drop "
    "red green blue yellow orange purple white black gray grey pink brown cube block box cylinder "
    "ball sphere mug cup bowl plate target marker object objects small smaller smallest large larger "
    "largest big bigger tall taller short shorter rank by size order height first second third "
    "arm gripper hand table one two three four five cm centimetres metres distance between"
).split()))
PAD, UNK = 0, 1
WORD_OFFSET = 2
STATE_OFFSET = WORD_OFFSET + len(WORDS)
NUM_STATE_BINS = 256
MIN_VOCAB = STATE_OFFSET + NUM_STATE_BINS
_WORD_ID = {w: WORD_OFFSET + i for i, w in enumerate(WORDS)}


def tokenize(instructions: list[str] | str, max_tokens: int) -> tuple[np.ndarray, np.ndarray]:
    """Token ids [b, max_tokens] int32 and mask [b, max_tokens] bool of instruction strings."""
    if isinstance(instructions, str):
        instructions = [instructions]
    ids = np.zeros((len(instructions), max_tokens), np.int32)
    mask = np.zeros((len(instructions), max_tokens), bool)
    for i, text in enumerate(instructions):
        words = [w for w in re.split(r"[^a-z0-9]+", text.lower()) if w][:max_tokens]
        ids[i, : len(words)] = [_WORD_ID.get(w, UNK) for w in words]
        mask[i, : len(words)] = True
    return ids, mask


def state_tokens(state: Float[Array, "b s"]) -> Int[Array, "b s"]:
    """pi0.5 discrete state: bins of [-1, 1] (values outside clip to the end bins), offset into the vocab."""
    edges = jnp.linspace(-1.0, 1.0, NUM_STATE_BINS + 1)[:-1]
    bins = jnp.clip(jnp.searchsorted(edges, state, side="right") - 1, 0, NUM_STATE_BINS - 1)
    return (STATE_OFFSET + bins).astype(jnp.int32)


class ImageEncoder(nnx.Module):
    """Per-view ViT: [..., H, W, 3] in [-1, 1] -> [..., P_img, out_width] (P_img = H*W / patch^2)."""

    def __init__(self, cfg: ImageEncoderConfig, image_hw: tuple[int, int], out_width: int, *, rngs: nnx.Rngs,
                 dtype=jnp.float32, param_dtype=jnp.float32):
        self.cfg, self.image_hw = cfg, image_hw
        n = (image_hw[0] // cfg.patch) * (image_hw[1] // cfg.patch)
        kw = dict(rngs=rngs, dtype=dtype, param_dtype=param_dtype)
        self.patch_embed = nnx.Linear(cfg.patch * cfg.patch * 3, cfg.width, **kw)
        self.pos_embed = nnx.Param(0.02 * jax.random.normal(rngs.params(), (n, cfg.width), param_dtype))
        self.blocks = nnx.List([_ViTBlock(cfg, **kw) for _ in range(cfg.depth)])
        self.norm = nnx.LayerNorm(cfg.width, **kw)
        self.proj = nnx.Linear(cfg.width, out_width, **kw)

    def __call__(self, images: Float[Array, "*lead h w 3"]) -> Float[Array, "*lead p d"]:
        p = self.cfg.patch
        *lead, h, w, c = images.shape
        x = images.reshape(-1, h // p, p, w // p, p, c).transpose(0, 1, 3, 2, 4, 5)
        x = self.patch_embed(x.reshape(x.shape[0], (h // p) * (w // p), p * p * c))
        x = x + self.pos_embed[...].astype(x.dtype)
        for blk in self.blocks:
            x = blk(x)
        x = self.proj(self.norm(x))
        return x.reshape(*lead, *x.shape[1:])


class _ViTBlock(nnx.Module):
    def __init__(self, cfg: ImageEncoderConfig, **kw):
        self.ln1 = nnx.LayerNorm(cfg.width, **{k: kw[k] for k in ("rngs", "dtype", "param_dtype")})
        self.attn = nnx.MultiHeadAttention(cfg.num_heads, cfg.width, decode=False, **kw)
        self.ln2 = nnx.LayerNorm(cfg.width, **kw)
        self.fc1 = nnx.Linear(cfg.width, cfg.mlp_dim, **kw)
        self.fc2 = nnx.Linear(cfg.mlp_dim, cfg.width, **kw)

    def __call__(self, x):
        x = x + self.attn(self.ln1(x))
        return x + self.fc2(jax.nn.gelu(self.fc1(self.ln2(x)), approximate=True))


def image_token_mask(image_masks: Bool[Array, "b v"], tokens_per_view: int) -> Bool[Array, "b vp"]:
    """A missing view masks all of its tokens (openpi's image_masks)."""
    return jnp.repeat(image_masks, tokens_per_view, axis=1)
