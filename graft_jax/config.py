"""Frozen configuration dataclasses of the graft, with the paper's defaults.

Every default comes from the paper's Appendix "Reference graft configurations"
(pi0.5-RoboTwin) unless a comment says otherwise. Presets live in PRESETS.
Imports nothing of hosts, benchmarks or mujoco.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, Literal

Mode = Literal["strict", "paper"]


@dataclasses.dataclass(frozen=True)
class BankConfig:
    """The bank builder of Algorithm 1 (top half)."""

    width: int = 1024  # d: the injection width (pi0.5 action-expert width)
    tap_channels: tuple[int, ...] = (1536, 1536, 1536, 1536)  # DA3-Giant, layers 19/27/33/39
    grid_hw: tuple[int, int] = (18, 24)  # P = 432 bank tokens per view
    image_hw: tuple[int, int] = (72, 96)  # H x W of the images K refers to (grid cells sample their pixels)
    num_views: int = 3  # overhead (primary), left wrist, right wrist
    num_anchors: int = 2  # E: wrist-camera optical centres
    fourier_bands: int = 10  # B: ~5 mm in the highest band at lambda ~ 0.5 m
    geometry_hidden: int | None = None  # hidden width of MLP(u); None -> width
    film_init_std: float = 1e-2
    out_init_std: float = 1e-2
    embed_scale: float = 0.25  # grid and view embeddings
    center_taps: bool = True
    center_fused: bool = True
    center_sample: bool = True
    max_depth: float = 10.0  # metres; depth beyond is invalid (m = 0)
    # "measured": the sensor's (simulator's) depth; "predicted": the frozen backbone's own metric depth
    # (paper Sec. problem: D* "measured by the sensor or predicted by the same frozen reconstruction model").
    depth_source: Literal["measured", "predicted"] = "measured"

    @property
    def num_tokens(self) -> int:
        return self.grid_hw[0] * self.grid_hw[1]


@dataclasses.dataclass(frozen=True)
class GraftConfig:
    """The bank-only injection of Algorithm 1 (bottom half) and its bank."""

    bank: BankConfig = BankConfig()
    num_blocks: int = 6  # M: grafted blocks (pi0.5: 12-17 of 18)
    host_width: int = 1024  # action-expert width; > bank.width adds bridges
    num_heads: int = 8  # per-view cross-attention heads (head dim = width / heads)
    residual_scale: float = 1.0  # rho
    logit_gain_init: float = 3.0
    logit_gain_max: float = 8.0
    qk_norm: bool = True
    # With qk_norm, logits = gain * cos(q, k) ("cosine", the paper's reading: within +-3 at init), or
    # gain * q.k / sqrt(head_dim) of the unit-RMS q, k ("sqrt_head_dim": sqrt(head_dim) times sharper).
    logit_scale: Literal["cosine", "sqrt_head_dim"] = "cosine"
    p_drop: float = 0.1  # whole-graft dropout, one draw per sample
    out_init_std: float = 1e-2  # W_O and W_merge init
    mode: Mode = "strict"

    @property
    def width(self) -> int:
        return self.bank.width

    @property
    def num_views(self) -> int:
        return self.bank.num_views

    @property
    def has_bridges(self) -> bool:
        return self.host_width > self.bank.width


# Graft presets of Table param-cost (paper App. "Reference graft configurations"). Each builds the paper's
# module sizes; `python -m graft_jax.cost` counts them (eval_shape, no allocation), and
# `python -m graft_jax.invariant --preset NAME` checks them (pi05-sized: ~150M params, ~10 s on a CPU).
PRESETS: dict[str, GraftConfig] = {
    # pi0.5-RoboTwin: DA3-Giant taps 4 x 1536, d = 1024, blocks 12-17 of 18 (M = 6), N = 3 views
    "pi05": GraftConfig(),
    # X-VLA-RoboTwin: same bank builder and topology, final 6 of its 24 action blocks
    "xvla": GraftConfig(),
    # pi0.5 with VGGT-Omega as the frozen backbone: taps 4 x 2048 (+2.1M in the tap projections)
    "pi05_vggt": GraftConfig(bank=BankConfig(tap_channels=(2048, 2048, 2048, 2048))),
    # Fast-WAM-RoboTwin: 30-block ActionDiT, grafted blocks 20-29 (M = 10)
    "fastwam": GraftConfig(num_blocks=10),
    # LingBot-VA-RoboTwin: final 10 blocks of a 3072-wide action stream, through linear bridges
    "lingbotva": GraftConfig(num_blocks=10, host_width=3072),
    # Laptop-CPU size (not in the paper): d = 64, 2 blocks, 6 x 8 grid, two 32-wide taps; tests and demos
    "mini": GraftConfig(
        bank=BankConfig(width=64, tap_channels=(32, 32), grid_hw=(6, 8)),
        num_blocks=2,
        host_width=64,
        num_heads=4,
    ),
}


def preset(name: str, **overrides) -> GraftConfig:
    """PRESETS[name] with top-level GraftConfig fields replaced (e.g. mode="paper")."""
    if name not in PRESETS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {name!r}")
    return dataclasses.replace(PRESETS[name], **overrides)


# ----------------------------------------------------------------------------- JSON round trip


def config_to_dict(cfg: Any) -> Any:
    """Frozen dataclass config -> JSON-able dict (tuples become lists, NumPy scalars Python ones)."""
    return _jsonable(dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else cfg)


def config_from_dict(cls: type, data: Mapping[str, Any]) -> Any:
    """Strict inverse of config_to_dict for nested frozen dataclasses (the type hints rebuild tuples
    and nested configs): an unknown or a missing field is a ValueError naming it."""
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown, missing = sorted(set(data) - names), sorted(names - set(data))
    if unknown or missing:
        raise ValueError(f"{cls.__name__}: unknown config fields {unknown}, missing config fields {missing}")
    hints = typing.get_type_hints(cls)
    return cls(**{k: _from_json(hints[k], v) for k, v in data.items()})


def _from_json(tp: Any, v: Any) -> Any:
    if v is None:
        return None
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) or dataclasses.is_dataclass(origin):
        return config_from_dict(tp if dataclasses.is_dataclass(tp) else origin, v)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            if arg is type(None):
                continue
            try:
                return _from_json(arg, v)
            except (TypeError, ValueError):
                continue
        return v
    if origin is tuple or tp is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_json(args[0], x) for x in v)
        if args:
            return tuple(_from_json(a, x) for a, x in zip(args, v, strict=True))
        return tuple(v)
    return v


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if getattr(x, "ndim", None) == 0:  # NumPy / JAX scalars
        return x.item()
    return x
