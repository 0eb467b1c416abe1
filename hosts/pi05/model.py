"""The pi0.5-like host as one NNX module, its observation/action pytrees and its parameter partitions.

``Pi05`` holds openpi's parameters (``trunk`` = expert 0 / PaliGemma LLM, ``expert`` = expert 1 / action
expert, ``action_in_proj``, ``time_mlp_in``, ``time_mlp_out``, ``action_out_proj``), the prefix encoders
(``image_encoder``, ``input_embedding``), the graft (``graft``, a graft_jax ``Graft``, or None), the
workspace frame of the bank (``frame_*``, fitted on the training split) and optionally a frozen
``backbone``. The computation lives in hosts/pi05/flow.py. Imports nothing of benchmarks.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct
from jaxtyping import Array, Bool, Float, Int

from graft_jax.bank import check_bank_inputs
from graft_jax.contract import WRIST_VIEW_IDS, expect_array
from graft_jax.geometry import FrameParams
from graft_jax.graft import Graft
from graft_jax.nnx_utils import jit_init
from hosts.pi05.config import HostConfig
from hosts.pi05.encoders import MIN_VOCAB, ImageEncoder
from hosts.pi05.gemma import Expert


@struct.dataclass
class Observation:
    """One batch of observations. Views in openpi order: 0 overhead, 1 left wrist, 2 right wrist.

    The spatial inputs (depth, K, T_cam_to_world, or precomputed ``taps``) are needed only by a graft.
    ``depth`` is optical-axis metres at image resolution [b v H W] or already on the grid [b v gh gw].
    """

    images: Float[Array, "b v h w 3"]  # float in [-1, 1]
    image_masks: Bool[Array, "b v"]
    state: Float[Array, "b s"]  # normalised to [-1, 1]; discretised to 256 bins inside the host
    tokens: Int[Array, "b l"]  # instruction ids (hosts/pi05/encoders.tokenize)
    token_mask: Bool[Array, "b l"]
    depth: Float[Array, "b v dh dw"] | None = None
    K: Float[Array, "b v 3 3"] | None = None
    T_cam_to_world: Float[Array, "b v 4 4"] | None = None
    taps: tuple[Float[Array, "b v p c"], ...] | None = None  # precomputed backbone taps (else backbone.taps)
    wrist_view_ids: tuple[int, ...] = struct.field(pytree_node=False, default=WRIST_VIEW_IDS)


@struct.dataclass
class Actions:
    """An action chunk [b, horizon, action_dim] (state/action layout: benchmarks/README.md)."""

    actions: Float[Array, "b horizon a"]


class FrameVar(nnx.Variable):
    """Workspace frame of the bank (graft_jax.geometry.FrameParams); fitted, never trained."""


class Pi05(nnx.Module):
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
        _check_backbone(cfg, backbone)
        self.graft = nnx.data(None)
        if cfg.graft is not None:
            self.graft = nnx.data(Graft(cfg.graft, **kw))
            e = cfg.graft.bank.num_anchors
            f = frame if frame is not None else _unit_frame(e)
            self.frame_centre = FrameVar(jnp.asarray(f.centre, jnp.float32).reshape(3))
            self.frame_scale = FrameVar(jnp.asarray(f.scale, jnp.float32).reshape(()))
            self.frame_hand_centres = FrameVar(jnp.asarray(f.hand_centres, jnp.float32).reshape(e, 3))
            self.frame_hand_scales = FrameVar(jnp.asarray(f.hand_scales, jnp.float32).reshape(e))
        self.backbone = nnx.data(backbone)

    def frame(self):
        """The bank's FrameParams (graft_jax.geometry) from the stored variables."""
        return FrameParams(
            centre=self.frame_centre[...],
            scale=self.frame_scale[...],
            hand_centres=self.frame_hand_centres[...],
            hand_scales=self.frame_hand_scales[...],
        )

    def set_frame(self, frame) -> None:
        """Store a fitted FrameParams (do this before training; checkpoints carry it)."""
        self.frame_centre[...] = jnp.asarray(frame.centre, jnp.float32).reshape(3)
        self.frame_scale[...] = jnp.asarray(frame.scale, jnp.float32).reshape(())
        self.frame_hand_centres[...] = jnp.asarray(frame.hand_centres, jnp.float32).reshape(-1, 3)
        self.frame_hand_scales[...] = jnp.asarray(frame.hand_scales, jnp.float32).reshape(-1)


def _unit_frame(num_anchors: int):
    """Identity frame (centre 0, scale 1): for parameter counts and tests only; fit the real one."""
    return FrameParams(
        centre=np.zeros(3),
        scale=np.ones(()),
        hand_centres=np.zeros((num_anchors, 3)),
        hand_scales=np.ones(num_anchors),
    )


def check_batch(cfg: HostConfig, batch, model: Pi05 | None = None) -> None:
    """Refuse a malformed (Observation, Actions) batch or a bare Observation before jit (ValueError
    naming the field, expected and received). With a grafted ``model`` the bank inputs are checked too."""
    obs, actions = batch if isinstance(batch, tuple) else (batch, None)
    b = expect_array(obs.images, "images", None)[0] if obs.images.ndim else None
    h, w = cfg.image_hw
    expect_array(obs.images, "images", (b, cfg.num_views, h, w, 3), kind="floating")
    expect_array(obs.image_masks, "image_masks", (b, cfg.num_views), kind="bool")
    expect_array(obs.state, "state", (b, cfg.state_dim), kind="floating")
    expect_array(obs.tokens, "tokens", (b, cfg.max_text_tokens), kind="integer")
    expect_array(obs.token_mask, "token_mask", (b, cfg.max_text_tokens), kind="bool")
    images = _concrete(obs.images)
    if images is not None:  # value checks only on concrete arrays (not under jit / eval_shape)
        lo, hi = float(np.min(images)), float(np.max(images))
        if lo < -1.0 - 1e-6 or hi > 1.0 + 1e-6 or not np.isfinite(lo + hi):
            raise ValueError(f"images: expected floats in [-1, 1] (openpi convention), got [{lo}, {hi}]")
        tok = np.asarray(obs.tokens)
        if tok.size and (tok.min() < 0 or tok.max() >= cfg.vocab_size):
            raise ValueError(f"tokens: expected ids in [0, {cfg.vocab_size}), got [{tok.min()}, {tok.max()}]")
    if actions is not None:
        expect_array(actions.actions, "actions", (b, cfg.horizon, cfg.action_dim), kind="floating")
    if model is not None and model.graft is not None:
        g = cfg.graft.bank
        if obs.depth is None or obs.K is None or obs.T_cam_to_world is None:
            raise ValueError("depth/K/T_cam_to_world: a grafted host needs all three (got None)")
        if obs.taps is None and model.backbone is None:
            raise ValueError("taps: a grafted host needs obs.taps or a backbone, got neither")
        taps = obs.taps if obs.taps is not None else jax.eval_shape(model.backbone.taps, obs.images)
        dshape = tuple(obs.depth.shape)
        if dshape[-2:] not in (tuple(g.grid_hw), (h, w)):
            raise ValueError(
                f"depth: expected [b, v, {h}, {w}] (image) or [b, v, {g.grid_hw[0]}, "
                f"{g.grid_hw[1]}] (grid), got {dshape}"
            )
        grid_depth = jax.ShapeDtypeStruct((*dshape[:-2], *g.grid_hw), obs.depth.dtype)
        check_bank_inputs(
            tuple(taps), grid_depth, obs.K, obs.T_cam_to_world, model.frame(), g, obs.wrist_view_ids
        )


def _concrete(x) -> np.ndarray | None:
    if not isinstance(x, (np.ndarray, jax.Array)):
        return None
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


# Parameter partitions (nnx filters). The trainer holds HOST fixed during the graft-only warmup and
# never gives BACKBONE to an optimizer; LORA exists only when cfg.lora_rank > 0.
GRAFT = nnx.All(nnx.Param, nnx.PathContains("graft"))
BACKBONE = nnx.PathContains("backbone")
LORA = nnx.All(nnx.LoRAParam, nnx.Not(nnx.PathContains("backbone")), nnx.Not(nnx.PathContains("graft")))
HOST = nnx.All(
    nnx.Param,
    nnx.Not(nnx.Any(nnx.PathContains("graft"), nnx.PathContains("backbone"), nnx.OfType(nnx.LoRAParam))),
)


def init_split(
    cfg: HostConfig, *filters, seed: int = 0, frame=None, dtype=jnp.float32, param_dtype=jnp.float32
) -> tuple:
    """(graphdef, *states) of a fresh Pi05 split by nnx filters (none: one state), initialised inside one
    jit (eager init compiles every shape; pi05_full initialises straight in param_dtype on the device).

    The one construction of fresh weights (create_host and benchmarks.policy.init_params): the key is
    jax.random.key(seed), JAX's default threefry, whose bits are the same on CPU, GPU and TPU (rbg's are
    not, and compile ~2-4x faster on the CPU); every run of benchmarks.train was initialised with it.
    """

    def make():
        return Pi05(cfg, rngs=nnx.Rngs(params=jax.random.key(seed)), frame=frame, dtype=dtype,
                    param_dtype=param_dtype)

    return jit_init(make, *filters)


def create_host(
    cfg: HostConfig, *, seed: int = 0, backbone=None, frame=None, dtype=jnp.float32, param_dtype=jnp.float32
) -> Pi05:
    """Build a Pi05 with fresh parameters (init_split's); the backbone is attached after."""
    _check_backbone(cfg, backbone)
    model = nnx.merge(*init_split(cfg, seed=seed, frame=frame, dtype=dtype, param_dtype=param_dtype))
    model.backbone = nnx.data(backbone)
    return model


def _check_backbone(cfg: HostConfig, backbone) -> None:
    if backbone is not None and cfg.graft is not None:
        got, want = tuple(backbone.tap_channels), tuple(cfg.graft.bank.tap_channels)
        if got != want:
            raise ValueError(f"backbone.tap_channels: the graft expects {want}, got {got}")
        if tuple(backbone.grid_hw) != tuple(cfg.graft.bank.grid_hw):
            raise ValueError(
                f"backbone.grid_hw: the graft expects {cfg.graft.bank.grid_hw}, got {backbone.grid_hw}"
            )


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
