"""Policies the graft attaches to, behind one registry: hosts/pi05 (a pi0.5-like VLA) and hosts/dit (a
DiT-style action expert, the world-action-model side). hosts/core holds what they share.

Every family module offers the same API: ``PRESETS``, ``HostConfig`` (its config class), ``Model`` (its
module class), ``get_preset``, ``init_split``, ``create_host``, ``count_params``, ``loss_fn``,
``sample_actions``, ``encode`` and ``velocity``; ``sample_attention`` (sample_actions plus each grafted
block's attention over every view, hosts.core.flow.sample_attention_with) is built on the last two; the
pytrees (Observation, Actions, ObsContext), the partitions (GRAFT, HOST, LORA, BACKBONE), ``check_batch``,
the banks (``make_banks``) and openpi's train-time image augmentation (``augment_observation``, and
``augment_images`` on pixels alone) are hosts.core's.
This module routes each call by preset name, config or model to its family, so benchmarks name a host
(``--host dit_mini_base``) and never branch on which one it is::

    import hosts
    cfg = hosts.get_preset("dit_mini", hosts.HostOverrides(horizon=8))
    model = hosts.create_host(cfg, seed=0)
    loss, metrics = hosts.loss_fn(model, (obs, actions), key)

Hosts import graft_jax; graft_jax never imports hosts. Nothing here imports benchmarks, mujoco or rerun.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

from hosts import dit, pi05
from hosts.core.augment import augment_images, augment_observation
from hosts.core.config import GraftOverrides, HostOverrides
from hosts.core.encoders import tokenize
from hosts.core.flow import MODES, bank_kv, make_banks, sample_attention_with
from hosts.core.layers import AttentionImpl, attend, fused_attend
from hosts.core.model import BACKBONE, GRAFT, HOST, LORA, Actions, ObsContext, Observation, check_batch

FAMILIES: dict[str, ModuleType] = {"pi05": pi05, "dit": dit}
PRESETS: dict[str, Any] = {name: cfg for fam in FAMILIES.values() for name, cfg in fam.PRESETS.items()}
assert len(PRESETS) == sum(len(f.PRESETS) for f in FAMILIES.values()), "preset names clash across families"


def family(x: Any) -> ModuleType:
    """The family module of a preset name, a host config or a host module (ValueError naming `host`)."""
    for fam in FAMILIES.values():
        if (isinstance(x, str) and x in fam.PRESETS) or isinstance(x, (fam.HostConfig, fam.Model)):
            return fam
    if isinstance(x, str):
        raise ValueError(f"host: unknown preset {x!r}; known: {sorted(PRESETS)}")
    raise ValueError(f"host: expected a preset name, host config or host module, got {type(x).__name__}")


def family_name(x: Any) -> str:
    """The FAMILIES key ("pi05", "dit") of a preset name, host config or host module."""
    fam = family(x)
    return next(k for k, m in FAMILIES.items() if m is fam)


def get_preset(name: str, overrides: HostOverrides | None = None):
    """PRESETS[name] of whichever family holds it, with `overrides` applied."""
    return family(name).get_preset(name, overrides)


def init_split(cfg, *filters, **kw) -> tuple:
    """(graphdef, *states) of a fresh host of cfg's family (hosts.core.model.init_split)."""
    return family(cfg).init_split(cfg, *filters, **kw)


def create_host(cfg, **kw):
    return family(cfg).create_host(cfg, **kw)


def count_params(cfg) -> dict[str, int]:
    return family(cfg).count_params(cfg)


def loss_fn(model, batch, key, train: bool = True, mode: str = "graft"):
    return family(model).loss_fn(model, batch, key, train=train, mode=mode)


def sample_actions(model, obs, key, num_steps: int | None = None, mode: str = "graft"):
    return family(model).sample_actions(model, obs, key, num_steps=num_steps, mode=mode)


def sample_attention(model, obs, key, num_steps: int | None = None, mode: str = "graft"):
    """(sample_actions' actions, attention [b M V P]): hosts.core.flow.sample_attention_with on the
    family's own encode and velocity."""
    fam = family(model)
    return sample_attention_with(fam.encode, fam.velocity, model, obs, key, num_steps=num_steps, mode=mode)


def encode(model, obs) -> ObsContext:
    return family(model).encode(model, obs)


def velocity(model, ctx: ObsContext, x_t, t, graft_kv=None, kappa=None, capture: list | None = None):
    return family(model).velocity(model, ctx, x_t, t, graft_kv, kappa, capture)


__all__ = [
    "BACKBONE",
    "FAMILIES",
    "GRAFT",
    "HOST",
    "LORA",
    "MODES",
    "PRESETS",
    "Actions",
    "AttentionImpl",
    "GraftOverrides",
    "HostOverrides",
    "ObsContext",
    "Observation",
    "attend",
    "augment_images",
    "augment_observation",
    "bank_kv",
    "check_batch",
    "count_params",
    "create_host",
    "encode",
    "family",
    "fused_attend",
    "get_preset",
    "init_split",
    "loss_fn",
    "make_banks",
    "sample_actions",
    "sample_attention",
    "tokenize",
    "velocity",
]
