"""Observation encoders every host shares: a per-view image encoder and the instruction/state tokeniser.

The image encoder is a SigLIP stand-in (patchify, learned position embedding, pre-LN transformer,
final LayerNorm, projection to the trunk width), applied to every view with shared weights, as
openpi applies one SigLIP to each camera. Tokenisation (numpy, outside jit):

* instruction: lower-cased, split on anything that is not a letter or digit, each word mapped to
  its index in ``WORDS`` (offset by the 2 specials: 0 = pad, 1 = unknown word), truncated/padded to
  ``max_text_tokens`` with a boolean mask;
* state (pi0.5 discrete state): every dimension, already normalised to [-1, 1], goes to one of 256
  bins, ``np.digitize(s, linspace(-1, 1, 257)[:-1]) - 1`` as openpi, and becomes token
  ``STATE_OFFSET + bin``. The host does this inside jit (``state_tokens``), so batches carry floats.

Imports nothing of benchmarks (graft_jax only for the config checks).
"""

from __future__ import annotations

import dataclasses
import re
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Bool, Float, Int

from graft_jax.config import is_ints, require, require_ints

WORDS = tuple(
    dict.fromkeys(
        (  # the fixed word list of the benchmark instructions; anything else is token 1 (unknown)
            "a an the to of on in into onto at by with and then next beside near left right front behind "
            "above below top bottom of from is it its place put move pick lift stack push reach grasp drop "
            "red green blue yellow orange purple white black gray grey pink brown cube block box cylinder "
            "ball sphere mug cup bowl plate target marker object objects small smaller smallest large larger "
            "largest big bigger tall taller short shorter rank by size order height first second third "
            "arm gripper hand table one two three four five cm centimetres metres distance between"
        ).split()
    )
)
PAD, UNK = 0, 1
WORD_OFFSET = 2
STATE_OFFSET = WORD_OFFSET + len(WORDS)
NUM_STATE_BINS = 256
MIN_VOCAB = STATE_OFFSET + NUM_STATE_BINS
_WORD_ID = {w: WORD_OFFSET + i for i, w in enumerate(WORDS)}


@dataclasses.dataclass(frozen=True)
class ImageEncoderConfig:
    """Patchify + pre-LN transformer per view (shared weights across views), projected to the trunk.

    stem_strides: () patchifies linearly (SigLIP's). Otherwise a convolutional stem (Xiao et al. 2021,
    "Early convolutions help transformers see better"): one 3x3 conv + GELU per stride, channels
    doubling up to `width` at the last, whose strides multiply to `patch`; the same tokens come out.
    Measured by benchmarks.analysis.localization_probe (touch_top, 256 scenes, 600 steps, one seed): the box
    top placed to 3.20 cm held-out with the conv stem, 3.66 cm with patchify (benchmarks/results/).
    """

    patch: int
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    stem_strides: tuple[int, ...] = ()
    # absent from configs written before it existed (the shipped base): those are linear patchify
    ADDED_FIELDS: ClassVar[tuple[str, ...]] = ("stem_strides",)

    def __post_init__(self):
        require_ints(self, "patch", "width", "depth", "mlp_dim", "num_heads")
        s = self.stem_strides
        ok = (isinstance(s, (tuple, list)) and len(s) == 0) or (is_ints(s) and int(np.prod(s)) == self.patch)
        require(ok, "stem_strides", s, f"() or positive strides whose product is patch {self.patch}")
        require(self.width % 2 ** max(len(s) - 1, 0) == 0, "stem_strides", s,
                f"no more strides than width {self.width} halves into (stem channels double per stride)")
        # head dim = width / num_heads (encoders.py)
        require(self.width % self.num_heads == 0, "num_heads", self.num_heads,
                f"a positive divisor of width {self.width}")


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
    """Per-view ViT: [..., H, W, 3] in [-1, 1] -> [..., P_img, out_width] (P_img = H*W / patch^2).

    Block parameters are stacked over depth and run with lax.scan (27 So400m-sized blocks compile as
    one); each stacked tensor takes one key, so initialising under jit/eval_shape traces ~20 RNG calls.
    """

    def __init__(
        self,
        cfg: ImageEncoderConfig,
        image_hw: tuple[int, int],
        out_width: int,
        *,
        rngs: nnx.Rngs,
        dtype=jnp.float32,
        param_dtype=jnp.float32,
    ):
        self.cfg, self.image_hw, self.dtype = cfg, image_hw, dtype
        n = (image_hw[0] // cfg.patch) * (image_hw[1] // cfg.patch)
        W, L, F, Hn = cfg.width, cfg.depth, cfg.mlp_dim, cfg.num_heads
        pin = cfg.patch * cfg.patch * 3

        def w(shape, fan_in):  # lecun normal
            return nnx.Param((jax.random.normal(rngs.params(), shape) / np.sqrt(fan_in)).astype(param_dtype))

        def const(shape, v):
            return nnx.Param(jnp.full(shape, v, param_dtype))

        cin = 3
        for i in range(len(cfg.stem_strides)):  # conv stem: channels double up to W at the last stride
            cout = W // 2 ** (len(cfg.stem_strides) - 1 - i)
            setattr(self, f"stem{i}_kernel", w((3, 3, cin, cout), 9 * cin))
            setattr(self, f"stem{i}_bias", const((cout,), 0.0))
            cin = pin = cout
        self.patch_kernel, self.patch_bias = w((pin, W), pin), const((W,), 0.0)
        self.pos_embed = nnx.Param((0.02 * jax.random.normal(rngs.params(), (n, W))).astype(param_dtype))
        self.ln1_scale, self.ln1_bias = const((L, W), 1.0), const((L, W), 0.0)
        self.qkv_kernel, self.qkv_bias = w((L, W, 3, Hn, W // Hn), W), const((L, 3, Hn, W // Hn), 0.0)
        self.out_kernel, self.out_bias = w((L, Hn, W // Hn, W), W), const((L, W), 0.0)
        self.ln2_scale, self.ln2_bias = const((L, W), 1.0), const((L, W), 0.0)
        self.fc1_kernel, self.fc1_bias = w((L, W, F), W), const((L, F), 0.0)
        self.fc2_kernel, self.fc2_bias = w((L, F, W), F), const((L, W), 0.0)
        self.norm_scale, self.norm_bias = const((W,), 1.0), const((W,), 0.0)
        self.proj_kernel, self.proj_bias = w((W, out_width), W), const((out_width,), 0.0)

    def embed_patches(self, images: Float[Array, "n h w 3"]) -> Float[Array, "n p width"]:
        """Patch embeddings before the position embedding: a linear patchify or the conv stem."""
        p, dt = self.cfg.patch, self.dtype
        n, h, w, c = images.shape
        if self.cfg.stem_strides:
            x = images.astype(dt)
            for i, stride in enumerate(self.cfg.stem_strides):
                k = getattr(self, f"stem{i}_kernel")[...].astype(dt)
                x = jax.lax.conv_general_dilated(
                    x, k, (stride, stride), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
                )
                x = jax.nn.gelu(x + getattr(self, f"stem{i}_bias")[...].astype(dt), approximate=True)
            x = x.reshape(n, (h // p) * (w // p), x.shape[-1])
        else:
            x = images.reshape(n, h // p, p, w // p, p, c).transpose(0, 1, 3, 2, 4, 5)
            x = x.reshape(n, (h // p) * (w // p), p * p * c).astype(dt)
        return x @ self.patch_kernel[...].astype(dt) + self.patch_bias[...].astype(dt)

    def __call__(self, images: Float[Array, "*lead h w 3"]) -> Float[Array, "*lead p d"]:
        dt = self.dtype
        *lead, h, w, c = images.shape
        x = self.embed_patches(images.reshape(-1, h, w, c))
        x = x + self.pos_embed[...].astype(dt)
        names = (
            "ln1_scale",
            "ln1_bias",
            "qkv_kernel",
            "qkv_bias",
            "out_kernel",
            "out_bias",
            "ln2_scale",
            "ln2_bias",
            "fc1_kernel",
            "fc1_bias",
            "fc2_kernel",
            "fc2_bias",
        )
        stacked = {k: getattr(self, k)[...].astype(dt) for k in names}
        x, _ = jax.lax.scan(lambda x, prm: (_vit_block(x, prm), None), x, stacked)
        x = _layer_norm(x, self.norm_scale[...].astype(dt), self.norm_bias[...].astype(dt))
        x = x @ self.proj_kernel[...].astype(dt) + self.proj_bias[...].astype(dt)
        return x.reshape(*lead, *x.shape[1:])


def _layer_norm(x, scale, bias, eps: float = 1e-6):
    x32 = x.astype(jnp.float32)
    mu = jnp.mean(x32, -1, keepdims=True)
    var = jnp.mean(jnp.square(x32 - mu), -1, keepdims=True)
    return ((x32 - mu) * jax.lax.rsqrt(var + eps)).astype(x.dtype) * scale + bias


def _vit_block(x, prm):
    """Pre-LN block: x + MHA(LN(x)); x + MLP(LN(x)) with tanh-GELU (SigLIP's)."""
    h = _layer_norm(x, prm["ln1_scale"], prm["ln1_bias"])
    q, k, v = jnp.einsum("btd,dcnh->cbtnh", h, prm["qkv_kernel"]) + prm["qkv_bias"][:, None, None]
    logits = jnp.einsum("btnh,bsnh->bnts", q, k, preferred_element_type=jnp.float32) / np.sqrt(q.shape[-1])
    att = jnp.einsum("bnts,bsnh->btnh", jax.nn.softmax(logits, axis=-1).astype(v.dtype), v)
    x = x + jnp.einsum("btnh,nhd->btd", att, prm["out_kernel"]) + prm["out_bias"]
    h = _layer_norm(x, prm["ln2_scale"], prm["ln2_bias"])
    h = jax.nn.gelu(h @ prm["fc1_kernel"] + prm["fc1_bias"], approximate=True)
    return x + h @ prm["fc2_kernel"] + prm["fc2_bias"]


def image_token_mask(image_masks: Bool[Array, "b v"], tokens_per_view: int) -> Bool[Array, "b vp"]:
    """A missing view masks all of its tokens (openpi's image_masks)."""
    return jnp.repeat(image_masks, tokens_per_view, axis=1)
