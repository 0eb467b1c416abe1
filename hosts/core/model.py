"""What every host module shares: the observation/action pytrees, the graft and its fitted frame, the
parameter partitions, the batch check and the one construction of fresh weights.

A host module subclasses ``GraftedPolicy`` and calls ``attach_graft`` at the end of its ``__init__``:
``self.graft`` (a graft_jax Graft or None), the frame variables ``frame_*`` and ``self.backbone`` then
have the same names and checkpoint paths in every host, so the partitions (GRAFT, HOST, LORA,
BACKBONE), the trainer's groups, ``graft_jax.invariant --checkpoint`` and the banks (hosts.core.flow)
work on any of them. The host's side of the graft contract (graft_jax.host.GraftedHost): its
``grafted_blocks`` and ``host_width``. Imports nothing of benchmarks.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct
from jaxtyping import Array, Bool, Float, Int

from graft_jax.bank import check_bank_inputs
from graft_jax.contract import WRIST_VIEW_IDS, expect_array
from graft_jax.geometry import FrameParams, fourier
from graft_jax.graft import Graft
from graft_jax.host import check_host
from graft_jax.nnx_utils import jit_init


@struct.dataclass
class Observation:
    """One batch of observations. Views in openpi order: 0 overhead, 1 left wrist, 2 right wrist.

    The spatial inputs (depth, K, T_cam_to_world, or precomputed ``taps``) are needed only by a graft.
    ``depth`` is optical-axis metres at image resolution [b v H W] or already on the grid [b v gh gw].
    ``predicted_depth``: the frozen backbone's metric depth on the grid, precomputed as ``taps`` are; read
    instead of ``depth`` when the bank's depth_source is "predicted" (None: backbone.depth(images)).
    The oracle ablations' privileged inputs, read only by a host whose ``oracle`` asks for them:
    ``oracle_attention`` (weights over the primary view's bank cells that replace the graft's primary
    attention) and ``oracle_offset`` (the true target minus each end effector, metres: one extra token).
    """

    images: Float[Array, "b v h w 3"]  # float in [-1, 1]
    image_masks: Bool[Array, "b v"]
    state: Float[Array, "b s"]  # normalised to [-1, 1]
    tokens: Int[Array, "b l"]  # instruction ids (hosts.core.encoders.tokenize)
    token_mask: Bool[Array, "b l"]
    depth: Float[Array, "b v dh dw"] | None = None
    K: Float[Array, "b v 3 3"] | None = None
    T_cam_to_world: Float[Array, "b v 4 4"] | None = None
    # precomputed backbone taps (else backbone.taps), on the bank's grid x BankConfig.tap_pool
    taps: tuple[Float[Array, "b v p c"], ...] | None = None
    predicted_depth: Float[Array, "b v gh gw"] | None = None  # precomputed (else backbone.depth)
    oracle_attention: Float[Array, "b p"] | None = None  # rows sum to 1 (oracle "attention")
    oracle_offset: Float[Array, "b e 3"] | None = None  # target - end effector e (oracle "token")
    wrist_view_ids: tuple[int, ...] = struct.field(pytree_node=False, default=WRIST_VIEW_IDS)


@struct.dataclass
class Actions:
    """An action chunk [b, horizon, action_dim] (state/action layout: benchmarks/README.md)."""

    actions: Float[Array, "b horizon a"]


@struct.dataclass
class ObsContext:
    """A host's encoding of one observation batch, computed once and read by every denoising step.

    cache: what the host's velocity reads (pi05: the prefix K/V and mask; dit: the observation tokens);
    probes: name -> (tokens [b s d], mask [b s]), the host's own tokens a linear probe reads
    (benchmarks.analysis.diagnostics: "prefix_out" = what the action expert attends to, "prefix_embed" = the
    raw embeddings before the host's encoder).
    """

    cache: Any
    probes: dict[str, tuple[Array, Array]]


class FrameVar(nnx.Variable):
    """Workspace frame of the bank (graft_jax.geometry.FrameParams); fitted, never trained."""


class GraftedPolicy(nnx.Module):
    """Base of every host module: cfg, dtype, the graft (or None), its frame and the frozen backbone."""

    def attach_graft(self, cfg, *, rngs: nnx.Rngs, backbone=None, frame=None, dtype=jnp.float32,
                     param_dtype=jnp.float32) -> None:
        check_backbone(cfg, backbone)
        self.graft = nnx.data(None)
        if cfg.graft is not None:
            check_host(self, cfg.graft)
            self.graft = nnx.data(Graft(cfg.graft, rngs=rngs, dtype=dtype, param_dtype=param_dtype))
            e = cfg.graft.bank.num_anchors
            f = frame if frame is not None else unit_frame(e)
            self.frame_centre = FrameVar(jnp.asarray(f.centre, jnp.float32).reshape(3))
            self.frame_scale = FrameVar(jnp.asarray(f.scale, jnp.float32).reshape(()))
            self.frame_hand_centres = FrameVar(jnp.asarray(f.hand_centres, jnp.float32).reshape(e, 3))
            self.frame_hand_scales = FrameVar(jnp.asarray(f.hand_scales, jnp.float32).reshape(e))
        self.backbone = nnx.data(backbone)

    @property
    def grafted_blocks(self) -> tuple[int, ...]:
        return self.cfg.grafted_blocks

    @property
    def host_width(self) -> int:
        return self.cfg.host_width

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


def unit_frame(num_anchors: int):
    """Identity frame (centre 0, scale 1): for parameter counts and tests only; fit the real one."""
    return FrameParams(
        centre=np.zeros(3),
        scale=np.ones(()),
        hand_centres=np.zeros((num_anchors, 3)),
        hand_scales=np.ones(num_anchors),
    )


def check_batch(cfg, batch, model: GraftedPolicy | None = None) -> None:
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
    oracle = getattr(cfg, "oracle", "none")
    if oracle == "attention":
        if cfg.graft is None:
            raise ValueError("oracle: 'attention' replaces a graft's attention; this host has no graft")
        if obs.oracle_attention is None:
            raise ValueError("oracle_attention: the host's oracle 'attention' needs it (weights [b, P] over "
                             "the primary view's bank cells), got None")
        p = cfg.graft.bank.num_tokens
        expect_array(obs.oracle_attention, "oracle_attention", (b, p), kind="floating")
    if oracle == "token":
        if obs.oracle_offset is None:
            raise ValueError("oracle_offset: the host's oracle 'token' needs it (target - each end effector, "
                             "[b, 2, 3] metres), got None")
        expect_array(obs.oracle_offset, "oracle_offset", (b, ORACLE_ANCHORS, 3), kind="floating")
    if model is not None and model.graft is not None:
        g = cfg.graft.bank
        if obs.depth is None or obs.K is None or obs.T_cam_to_world is None:
            raise ValueError("depth/K/T_cam_to_world: a grafted host needs all three (got None)")
        if obs.taps is None and model.backbone is None:
            raise ValueError("taps: a grafted host needs obs.taps or a backbone, got neither")
        taps = obs.taps if obs.taps is not None else jax.eval_shape(model.backbone.taps, obs.images)
        if g.depth_source == "predicted":
            if obs.predicted_depth is None and not hasattr(model.backbone, "depth"):
                raise ValueError("predicted_depth: depth_source 'predicted' needs obs.predicted_depth (the "
                                 "backbone's depth, precomputed) or a backbone with depth(images), got "
                                 "neither")
            if obs.predicted_depth is not None:  # the backbone's grid: the bank's x tap_pool
                expect_array(obs.predicted_depth, "predicted_depth", (b, cfg.num_views, *g.tap_grid_hw),
                             "b v gh gw (metres, on the backbone's grid)", kind="floating")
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


# The oracle token (hosts' cfg.oracle "token"): target - each end effector, / ORACLE_SCALE metres, clipped to
# [-1, 1] and Fourier-encoded with the bank's default bands, as the bank encodes its hand-relative points.
ORACLE_ANCHORS, ORACLE_SCALE, ORACLE_BANDS = 2, 0.5, 10


def oracle_features(offset: Float[Array, "b e 3"]) -> Float[Array, "b f"]:
    """The oracle token's input features: fourier(clip(offset / ORACLE_SCALE)) of every anchor, flattened."""
    x = jnp.clip(offset.astype(jnp.float32) / ORACLE_SCALE, -1.0, 1.0)
    return fourier(x, ORACLE_BANDS).reshape(offset.shape[0], -1)


def oracle_feature_dim() -> int:
    return ORACLE_ANCHORS * 3 * (2 * ORACLE_BANDS + 1)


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
    module_cls, cfg, *filters, seed: int = 0, frame=None, dtype=jnp.float32, param_dtype=jnp.float32
) -> tuple:
    """(graphdef, *states) of a fresh host module split by nnx filters (none: one state), initialised
    inside one jit (eager init compiles every shape; full sizes initialise straight in param_dtype on
    the device).

    The one construction of fresh weights (every host's create_host and benchmarks.policy.init_params):
    the key is jax.random.key(seed), JAX's default threefry, whose bits are the same on CPU, GPU and TPU
    (rbg's are not, and compile ~2-4x faster on the CPU); every run of benchmarks.run.train was initialised
    with it.
    """

    def make():
        return module_cls(cfg, rngs=nnx.Rngs(params=jax.random.key(seed)), frame=frame, dtype=dtype,
                          param_dtype=param_dtype)

    return jit_init(make, *filters)


def create_host(
    module_cls, cfg, *, seed: int = 0, backbone=None, frame=None, dtype=jnp.float32, param_dtype=jnp.float32
):
    """A host module with fresh parameters (init_split's); the backbone is attached after."""
    check_backbone(cfg, backbone)
    model = nnx.merge(*init_split(module_cls, cfg, seed=seed, frame=frame, dtype=dtype,
                                  param_dtype=param_dtype))
    model.backbone = nnx.data(backbone)
    return model


def check_backbone(cfg, backbone) -> None:
    if backbone is not None and cfg.graft is not None:
        got, want = tuple(backbone.tap_channels), tuple(cfg.graft.bank.tap_channels)
        if got != want:
            raise ValueError(f"backbone.tap_channels: the graft expects {want}, got {got}")
        bank = cfg.graft.bank  # the taps come on the bank's grid x tap_pool (the bank pools them onto it)
        if tuple(backbone.grid_hw) != tuple(bank.tap_grid_hw):
            pooled = f" (grid_hw {bank.grid_hw} x tap_pool {bank.tap_pool})" if bank.tap_pool > 1 else ""
            raise ValueError(
                f"backbone.grid_hw: the graft expects {bank.tap_grid_hw}{pooled}, got {backbone.grid_hw}"
            )


