"""hosts.pi05: a pi0.5-like flow-matching policy, structurally identical to openpi's ``Pi0(pi05=True)``.

    python -m hosts.pi05 --preset pi05_full --count --json   # parameter counts (jax.eval_shape)

Owns the pi05 presets (``PRESETS``: mini, conv-stem mini, tiny, one-GPU, openpi's full size; ``*_base``
ungrafted), ``HostConfig``, ``Model`` (a Gemma prefix trunk over image, instruction and 256-bin state
tokens; an action expert with adaptive RMSNorm whose grafted blocks get ``kappa * Delta_i``) and the
family API of hosts/__init__.py; openpi's weights load through hosts/pi05/openpi_params.py. The API in
use (modes, partitions, LoRA, the frame, another backbone, openpi's reference path): docs/architecture.md,
"hosts.pi05 in use". Imports nothing of benchmarks, mujoco or rerun.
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
