"""hosts.dit: a DiT-style flow-matching action expert, the paper's world-action-model side of the hosts.

Blocks: adaLN-Zero flow-time conditioning, self-attention over the action tokens, cross-attention to the
observation tokens of its own small encoder (per-view image encoder, instruction embeddings, a state
token); the graft adds ``kappa * Delta_i`` to the action states before each grafted block (default: the
last third), through graft_jax.host.inject, exactly as on hosts.pi05. The paper's Fast-WAM recipe (graft
only, host frozen) is benchmarks.run.train's ``--finetune graft_only``.

API (the same as hosts.pi05's; benchmarks take it through ``hosts`` by preset name)::

    from hosts.dit import PRESETS, get_preset, create_host, loss_fn, sample_actions, encode, velocity
    cfg = PRESETS["dit_mini"]                      # DiTConfig; "dit_mini_base" has no graft
    model = create_host(cfg, seed=0, frame=fitted_frame)
    loss, metrics = loss_fn(model, (obs, actions), key, train=True, mode="graft")   # hosts.core pytrees
    actions = sample_actions(model, obs, key, num_steps=10, mode="graft")

* Presets: mini (CPU), mini_wide (width 2x the injection: the graft through bridges), tiny and tiny_wide
  (tests), gpu, and the full sizes fastwam and wide_full (counts: ``python -m hosts --preset dit_fastwam
  --count``); ``*_base`` without a graft.
* LoRA: ``cfg.replace(lora_rank=r)`` adds rank-r adapters (``nnx.LoRALinear``, B = 0 at init) on every
  block's attention and MLP projections (``LORA``; benchmarks.run.train's ``--finetune lora``).

Imports nothing of benchmarks, mujoco or rerun.
"""

from hosts.core.config import HostOverrides
from hosts.core.model import BACKBONE, GRAFT, HOST, LORA, Actions, ObsContext, Observation, check_batch
from hosts.dit.config import PRESETS, DiTConfig, get_preset, graft_config_for
from hosts.dit.flow import embed_obs, encode, loss_fn, sample_actions, velocity
from hosts.dit.model import DiT, DiTBlock, count_params, create_host, init_split

Model = DiT  # hosts' common API: the family's module class
HostConfig = DiTConfig  # hosts' common API: the family's config class

__all__ = [
    "BACKBONE",
    "GRAFT",
    "HOST",
    "LORA",
    "PRESETS",
    "Actions",
    "DiT",
    "DiTBlock",
    "DiTConfig",
    "HostConfig",
    "HostOverrides",
    "Model",
    "ObsContext",
    "Observation",
    "check_batch",
    "count_params",
    "create_host",
    "embed_obs",
    "encode",
    "get_preset",
    "graft_config_for",
    "init_split",
    "loss_fn",
    "sample_actions",
    "velocity",
]
