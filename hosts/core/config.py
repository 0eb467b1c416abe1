"""What every host family's config shares: which blocks are grafted, and the run-time overrides.

A host config (hosts.pi05.HostConfig, hosts.dit.DiTConfig) is a frozen dataclass with the observation and
action fields benchmarks.policy reads (image_hw, num_views, vocab_size, max_text_tokens, state_dim,
action_dim, horizon, num_steps, lora_rank, image, grafted, graft) and two methods: ``grafted_blocks``
(a property) and ``refit(tap_channels=None, **fields)`` (host fields replaced, the graft re-derived for
them). ``HostOverrides`` is the typed subset a CLI replaces on any of them, ``GraftOverrides`` a run's graft
switches over the preset's graft. Imports nothing of benchmarks.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Literal

from graft_jax.config import (
    BankConfig,
    Coordinates,
    DepthSource,
    GainParam,
    GraftConfig,
    LogitScale,
    is_int,
    is_ints,
    is_real,
    require,
    require_literals,
)
from hosts.core.layers import AttentionImpl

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
    """Fields of a host preset that a run replaces; None keeps the preset's (benchmarks.run.train:
    ``--host-overrides.horizon 8``, ``--host-overrides.stem-strides 2 2 3``). The graft follows (refit)."""

    horizon: int | None = None
    num_steps: int | None = None  # Euler steps of sample_actions
    grafted: Grafted | None = None
    stem_strides: tuple[int, ...] | None = None  # image.stem_strides: () patchifies
    # the oracle ablations (benchmarks.run.ablate): "attention" replaces the graft's primary attention by the
    # target's cells, "token" adds the true target offsets as one observation token (families with `oracle`)
    oracle: Literal["none", "attention", "token"] | None = None
    oracle_mass: float | None = None  # "attention": the share on the target's cells (the rest uniform)
    attention: AttentionImpl | None = None  # the host's attention kernel (hosts.core.layers.attend)
    ADDED_FIELDS: ClassVar[tuple[str, ...]] = ("oracle", "oracle_mass", "attention")  # not in old configs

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


@dataclasses.dataclass(frozen=True)
class GraftOverrides:
    """A run's graft switches, the one place each is declared (benchmarks.run.train's ``--graft.tap-pool 2``,
    benchmarks.run.experiment's and the ablation arms' too). ``apply`` sets the GraftConfig/BankConfig fields;
    warmup_steps and lr_scale are the graft group's schedule, which the trainer reads. The defaults are
    every preset's graft (tests/test_config_validation.py checks it), so GraftOverrides() changes nothing."""

    p_drop: float = 0.1  # whole-graft dropout, one Bernoulli per sample shared by every grafted block
    out_init_std: float = 1e-2  # graft output projections (W_O, W_merge, W_out) init std
    logit_scale: LogitScale = "cosine"
    logit_gain_init: float = 3.0  # the clamped logit gain's init (the paper's 3, at most its clamp 8)
    logit_gain_max: float = 8.0
    logit_gain_param: GainParam = "linear"
    # "bank": the builder centres the tokens keys and values both read (the paper's); "keys": only the keys
    # read them centred (GraftConfig.center_keys), so uniform attention is a mean-pooled path
    center: Literal["bank", "keys"] = "bank"
    # weight of the loss pulling the primary attention onto the target's 3x3 cells (needs shards with the
    # privileged target); 0: the paper's flow loss alone
    attention_loss: float = 0.0
    tap_pool: int = 1  # k > 1: the bank on the taps' grid / k, each tap mean-pooled k x k (pooled_bank)
    # the bank's geometry (the geometry ablations): what u encodes, its Fourier bands B (None: the
    # preset's; 0: raw coordinates) and its depth ("predicted": the frozen backbone's, once per frame)
    coordinates: Coordinates = "world_hand"
    fourier_bands: int | None = None
    depth_source: DepthSource = "measured"
    warmup_steps: int = 0  # the run's first steps train the graft alone, the host held fixed
    lr_scale: float = 1.0  # the graft group's peak and end learning rates, x the optimizer's
    # the geometric logit bias -||p_j - q_h||^2 / (2 sigma_h^2) of every grafted view (GraftConfig)
    geometric_bias: bool = False
    geometric_sigma_init: float = 0.1  # its sigma_h's init (metres), learned in log space
    # absent from configs written before they existed: those ran these defaults
    ADDED_FIELDS: ClassVar[tuple[str, ...]] = (
        "logit_gain_init", "logit_gain_max", "logit_gain_param", "center", "attention_loss", "tap_pool",
        "coordinates", "fourier_bands", "depth_source", "geometric_bias", "geometric_sigma_init")

    def __post_init__(self):
        require(is_real(self.p_drop) and 0 <= self.p_drop < 1, "p_drop", self.p_drop,
                "a probability in [0, 1)")
        require(is_real(self.out_init_std) and self.out_init_std >= 0, "out_init_std", self.out_init_std,
                "a finite std >= 0")
        require(is_real(self.lr_scale) and self.lr_scale > 0, "lr_scale", self.lr_scale,
                "a finite factor > 0 (of the optimizer's learning rates)")
        require(is_real(self.attention_loss) and self.attention_loss >= 0, "attention_loss",
                self.attention_loss, "a finite weight >= 0")
        require(is_int(self.tap_pool), "tap_pool", self.tap_pool, "a positive int (1: the unpooled bank)")
        gain = self.logit_gain_init
        require(is_real(gain) and gain > 0, "logit_gain_init", gain,
                "a finite gain > 0, at most logit_gain_max")
        bands = self.fourier_bands
        require(bands is None or is_int(bands, low=0), "fourier_bands", bands,
                "None (the preset's) or an int >= 0")
        require(is_int(self.warmup_steps, low=0), "warmup_steps", self.warmup_steps, "an int >= 0")
        require(isinstance(self.geometric_bias, bool), "geometric_bias", self.geometric_bias, "a bool")
        require(is_real(self.geometric_sigma_init) and self.geometric_sigma_init > 0, "geometric_sigma_init",
                self.geometric_sigma_init, "a finite length > 0 (metres)")
        require_literals(self)

    def apply(self, graft: GraftConfig) -> GraftConfig:
        """graft with these switches set (its own checks name a value that does not fit)."""
        bank = dataclasses.replace(
            graft.bank, out_init_std=self.out_init_std, coordinates=self.coordinates,
            fourier_bands=graft.bank.fourier_bands if self.fourier_bands is None else self.fourier_bands,
            depth_source=self.depth_source, center_sample=self.center == "bank",
        )
        return dataclasses.replace(
            graft, bank=pooled_bank(bank, self.tap_pool), p_drop=self.p_drop, out_init_std=self.out_init_std,
            logit_scale=self.logit_scale, logit_gain_init=self.logit_gain_init,
            logit_gain_max=self.logit_gain_max, logit_gain_param=self.logit_gain_param,
            center_keys=self.center == "keys", attention_loss=self.attention_loss,
            geometric_bias=self.geometric_bias, geometric_sigma_init=self.geometric_sigma_init,
        )


def pooled_bank(bank: BankConfig, tap_pool: int) -> BankConfig:
    """bank with tap_pool k over the same taps' grid (bank.tap_grid_hw): grid_hw = that grid / k, so the
    same backbone feeds it ((18, 24) -> (9, 12) at k = 2); ValueError naming tap_pool where k does not
    divide it."""
    taps_hw = bank.tap_grid_hw
    if not is_int(tap_pool) or taps_hw[0] % tap_pool or taps_hw[1] % tap_pool:
        raise ValueError(f"tap_pool: expected a positive divisor of the taps' grid {taps_hw}, "
                         f"got {tap_pool!r}")
    grid = (taps_hw[0] // tap_pool, taps_hw[1] // tap_pool)
    return dataclasses.replace(bank, grid_hw=grid, tap_pool=tap_pool)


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
