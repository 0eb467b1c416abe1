"""hosts.pi05: a pi0.5-like flow-matching policy, structurally identical to openpi's ``Pi0(pi05=True)``.

Structure (openpi ``models/pi0.py`` + ``gemma.py``): a prefix trunk (expert 0: Gemma, plain RMSNorm) over
[image tokens of 3 views | instruction tokens | 256-bin state tokens], bidirectional, its K/V cached once
per observation; an action expert (expert 1: Gemma with adaptive RMSNorm on the flow time) whose action
tokens attend to the prefix K/V and to each other; the graft adds ``kappa * Delta_i`` to the action states
before each grafted block (default: the last third). Loading openpi weights: hosts/pi05/openpi_params.py.

API (stable; the trainer codes against it)::

    from hosts.pi05 import PRESETS, HostOverrides, get_preset, create_host, Observation, Actions, loss_fn
    cfg = PRESETS["pi05_mini"]                      # HostConfig; "pi05_mini_base" has no graft
    cfg = get_preset("pi05_mini", HostOverrides(horizon=8))   # the one registry, fields replaced
    model = create_host(cfg, seed=0, backbone=recon, frame=fitted_frame,   # frame: graft_jax FrameParams
                        dtype=jnp.float32, param_dtype=jnp.float32)        # bf16 on GPU
    obs = Observation(images=[b,3,H,W,3] in [-1,1], image_masks=[b,3] bool, state=[b,s] in [-1,1],
                      tokens=[b,L] int32, token_mask=[b,L] bool,          # tokenize(instructions, L)
                      depth=[b,3,H,W] metres (or [b,3,gh,gw]), K=[b,3,3,3], T_cam_to_world=[b,3,4,4],
                      taps=None (or precomputed taps), predicted_depth=None (or the backbone's, precomputed:
                      depth_source "predicted"), wrist_view_ids=graft_jax.contract.WRIST_VIEW_IDS)
    batch = (obs, Actions(actions=[b, horizon, action_dim]))
    check_batch(cfg, batch, model)                  # ValueError naming the field (banks too); before jit
    loss, metrics = loss_fn(model, batch, key, train=True, mode="graft")   # scalar f32, {"loss","kappa"}
    actions = sample_actions(model, obs, key, num_steps=10, mode="graft")  # [b, horizon, action_dim]

* ``mode``: "graft" (normal), "bank_off" (zero banks), "bank_shuffle" (banks rolled by one sample
  across the batch), "base" (graft skipped). kappa = draw_kappa(key, b, p_drop) only when train=True.
* Jit over nnx.split state with graft_jax.nnx_utils: ``fn, state = jit_split(sample_actions, model)``,
  then ``fn(state, obs, key)`` (``jit_init`` builds a module inside one jit).
* Parameter partitions (nnx filters): ``GRAFT`` (graft + bank builder), ``HOST`` (everything of the
  policy except graft, backbone and LoRA adapters), ``LORA`` (adapters, cfg.lora_rank > 0),
  ``BACKBONE`` (frozen; never give it to an optimizer; the host stop-gradients its taps).
  What each training stage updates is benchmarks.train's choice (graft_jax.train groups these).
* LoRA: ``cfg.replace(lora_rank=r)`` adds rank-r adapters (B = 0 at init) on q/kv/attn_vec/gating/linear
  einsums of the action expert.
* Frame: ``model.set_frame(frame)`` stores the fitted workspace frame as ``FrameVar`` variables (not
  Params: no optimizer touches them; ``nnx.state(model)`` carries them into every checkpoint).
* Another backbone: ``cfg.replace(graft=graft_config_for(cfg, tap_channels=bb.tap_channels,
  grid_hw=bb.grid_hw))``; create_host refuses a backbone whose taps do not match the graft.
* openpi reference path (bypasses image encoder and embedder): ``joint_velocity``, ``prefix_cache``,
  ``cached_velocity``, ``sample_from_prefix`` on given prefix embeddings.
* Presets: ``PRESETS`` is the one registry (mini, conv-stem mini, tiny for tests, one-GPU, openpi's
  full size; ``*_base`` without a graft); runs store the name. ``cfg.refit(tap_channels, **fields)``
  replaces host fields and re-derives the graft for them; ``HostOverrides`` is the typed set a CLI takes.
* Hosts' common API (hosts/__init__.py; hosts.dit has the same): ``Model``, ``encode(model, obs)`` ->
  ObsContext and ``velocity(model, ctx, x_t, t, graft_kv, kappa, capture)``, beside loss_fn and
  sample_actions. The pytrees, partitions, check_batch and the graft plumbing are hosts.core's.
* Fresh weights: ``create_host(cfg, seed=s)`` and ``init_split(cfg, *filters, seed=s)`` (nnx.split by
  the filters, e.g. GRAFT, LORA, HOST, ...) give the same leaves for the same seed (threefry keys).
* ``python -m hosts.pi05 --preset pi05_full --count --json``: parameter counts (jax.eval_shape;
  ``count_params(cfg)``).

Imports nothing of benchmarks, mujoco or rerun.
"""

from hosts.core.config import HostOverrides
from hosts.core.encoders import ImageEncoder, ImageEncoderConfig, tokenize
from hosts.core.model import ObsContext
from hosts.pi05.config import (
    PRESETS,
    HostConfig,
    get_preset,
    graft_config_for,
)
from hosts.pi05.flow import (
    MODES,
    cached_velocity,
    embed_prefix,
    encode,
    graft_inputs,
    joint_velocity,
    loss_fn,
    make_banks,
    prefix_cache,
    sample_actions,
    sample_from_prefix,
    velocity,
)
from hosts.pi05.gemma import GEMMA_VARIANTS, GemmaConfig
from hosts.pi05.model import (
    BACKBONE,
    GRAFT,
    HOST,
    LORA,
    Actions,
    Observation,
    Pi05,
    check_batch,
    count_params,
    create_host,
    init_split,
)

Model = Pi05  # hosts' common API: the family's module class

__all__ = [
    "BACKBONE",
    "GEMMA_VARIANTS",
    "GRAFT",
    "HOST",
    "LORA",
    "MODES",
    "PRESETS",
    "Actions",
    "GemmaConfig",
    "HostConfig",
    "HostOverrides",
    "ImageEncoder",
    "ImageEncoderConfig",
    "Model",
    "ObsContext",
    "Observation",
    "Pi05",
    "cached_velocity",
    "check_batch",
    "count_params",
    "create_host",
    "embed_prefix",
    "encode",
    "get_preset",
    "graft_config_for",
    "graft_inputs",
    "init_split",
    "joint_velocity",
    "loss_fn",
    "make_banks",
    "prefix_cache",
    "sample_actions",
    "sample_from_prefix",
    "tokenize",
    "velocity",
]
