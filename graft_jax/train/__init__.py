"""Host-agnostic training parts: openpi's optimizer, grouped train state/step, orbax checkpoints
(the one format: strict, checksummed loading; a run's graft by load_graft), data-parallel/FSDP
sharding, JSONL metrics and progress.

Imports nothing of hosts, benchmarks, mujoco or rerun.
"""

from graft_jax.train.checkpoint import CheckpointManager, check_params_match, fingerprint, load_graft
from graft_jax.train.metrics import MetricsLog, Progress
from graft_jax.train.optimizer import (
    OptimizerConfig,
    clip_global_norm,
    global_norm,
    lr_schedule,
    make_optimizer,
)
from graft_jax.train.sharding import data_sharding, fsdp_sharding, make_mesh, replicated, shard_batch
from graft_jax.train.state import TrainState, init_train_state, make_train_step

__all__ = [
    "CheckpointManager",
    "MetricsLog",
    "OptimizerConfig",
    "Progress",
    "TrainState",
    "check_params_match",
    "clip_global_norm",
    "data_sharding",
    "fingerprint",
    "fsdp_sharding",
    "global_norm",
    "init_train_state",
    "load_graft",
    "lr_schedule",
    "make_mesh",
    "make_optimizer",
    "make_train_step",
    "replicated",
    "shard_batch",
]
