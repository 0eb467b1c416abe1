"""What every host family's config shares: which blocks are grafted, and the run-time overrides.

A host config (hosts.pi05.HostConfig, hosts.dit.DiTConfig) is a frozen dataclass with the observation and
action fields benchmarks.policy reads (image_hw, num_views, vocab_size, max_text_tokens, state_dim,
action_dim, horizon, num_steps, lora_rank, image, grafted, graft) and two methods: ``grafted_blocks``
(a property) and ``refit(tap_channels=None, **fields)`` (host fields replaced, the graft re-derived for
them). ``HostOverrides`` is the typed subset a CLI replaces on any of them. Imports nothing of benchmarks.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Literal

from graft_jax.config import BankConfig, GraftConfig, is_int, is_ints, require

Grafted = Literal["last_third", "all"] | tuple[int, ...]


def check_grafted(grafted: Any, depth: int) -> None:
    """'last_third', 'all' or increasing, distinct block ids in [0, depth) (ValueError naming `grafted`)."""
    ok = (grafted in ("last_third", "all") if isinstance(grafted, str)
          else is_ints(grafted, low=0) and list(grafted) == sorted(set(grafted)) and grafted[-1] < depth)
    require(ok, "grafted", grafted, f"'last_third', 'all' or increasing, distinct block ids in [0, {depth})")


def check_graft(host: Any, depth: int, width: int, width_name: str) -> None:
    """The graft a host config carries fits it (ValueError naming the field): every family's one check of
    its `grafted` blocks and of `graft` (None, or a GraftConfig of the host's width, views and blocks)."""
    check_grafted(host.grafted, depth)
    g = host.graft
    if g is None:
        return
    require(isinstance(g, GraftConfig), "graft", g, "None (the base host) or a GraftConfig")
    blocks = grafted_blocks(host.grafted, depth)
    require(g.num_blocks == len(blocks), "graft.num_blocks", g.num_blocks,
            f"the number of grafted blocks {blocks}")
    require(g.host_width == width, "graft.host_width", g.host_width, f"the {width_name} {width}")
    require(g.num_views == host.num_views, "graft.num_views", g.num_views,
            f"the host's num_views {host.num_views}")


def grafted_blocks(grafted: Grafted, depth: int) -> tuple[int, ...]:
    """Host blocks that receive H <- H + kappa * Delta before them (the paper's default: the last third)."""
    if grafted == "last_third":
        return tuple(range(depth - depth // 3, depth))
    if grafted == "all":
        return tuple(range(depth))
    return tuple(grafted)


@dataclasses.dataclass(frozen=True)
class HostOverrides:
    """Fields of a host preset that a run replaces; None keeps the preset's (benchmarks.train:
    ``--host-overrides.horizon 8``, ``--host-overrides.stem-strides 2 2 3``). The graft follows (refit)."""

    horizon: int | None = None
    num_steps: int | None = None  # Euler steps of sample_actions
    grafted: Grafted | None = None
    stem_strides: tuple[int, ...] | None = None  # image.stem_strides: () patchifies
    # the oracle ablations (benchmarks.ablate): "attention" replaces the graft's primary attention by the
    # target's cells, "token" adds the true target offsets as one observation token (families with `oracle`)
    oracle: Literal["none", "attention", "token"] | None = None
    oracle_mass: float | None = None  # "attention": the share on the target's cells (the rest uniform)
    ADDED_FIELDS: ClassVar[tuple[str, ...]] = ("oracle", "oracle_mass")  # absent from older configs

    def __post_init__(self):
        for name in ("horizon", "num_steps"):
            v = getattr(self, name)
            require(v is None or is_int(v), name, v, "None (the preset's) or a positive int")

    def apply(self, cfg):
        """cfg (any host family's config) with every set field replaced; its own checks name a value that
        does not fit."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields = {k: v for k, v in fields.items() if v is not None}
        for name in ("oracle", "oracle_mass"):
            if name in fields and not hasattr(cfg, name):
                raise ValueError(f"{name}: the {type(cfg).__name__} host has no oracle inputs (the dit "
                                 f"family has), got {fields[name]!r}")
        if "stem_strides" in fields:
            fields["image"] = dataclasses.replace(cfg.image, stem_strides=fields.pop("stem_strides"))
        return cfg.refit(**fields) if fields else cfg


def graft_config_for(
    host: Any,
    tap_channels: tuple[int, ...],
    *,
    num_heads: int,
    grid_hw: tuple[int, int] = (18, 24),
    width: int | None = None,
    **kw,
) -> GraftConfig:
    """The graft of a host config: M = its number of grafted blocks, host_width = its block width, the
    injection width d = width (default: the host's; narrower adds the bias-free linear bridges)."""
    bank = BankConfig(
        width=width or host.host_width, tap_channels=tuple(tap_channels), grid_hw=grid_hw,
        num_views=host.num_views, image_hw=host.image_hw,  # K and the depth grid refer to the host's images
    )
    return GraftConfig(bank=bank, num_blocks=len(host.grafted_blocks), host_width=host.host_width,
                       num_heads=num_heads, **kw)


def refit_graft(graft: GraftConfig, host: Any, tap_channels: tuple[int, ...] | None = None) -> GraftConfig:
    """graft re-derived for a changed host: views, image size, number of grafted blocks and host width
    follow it; a bridged graft keeps its injection width, an unbridged one takes the new host width."""
    bank = dataclasses.replace(
        graft.bank, width=graft.bank.width if graft.has_bridges else host.host_width,
        num_views=host.num_views, image_hw=host.image_hw,
        tap_channels=graft.bank.tap_channels if tap_channels is None else tuple(tap_channels),
    )
    return dataclasses.replace(graft, bank=bank, num_blocks=len(host.grafted_blocks),
                               host_width=host.host_width)
