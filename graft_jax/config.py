"""Frozen configuration dataclasses of the graft, with the paper's defaults.

Every default comes from the paper's Appendix "Reference graft configurations"
(pi0.5-RoboTwin) unless a comment says otherwise. Presets live in PRESETS.
Imports nothing of hosts, benchmarks or mujoco.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import types
import typing
from collections.abc import Mapping
from typing import Any, ClassVar, Literal

from graft_jax.contract import MAX_DEPTH

Mode = Literal["strict", "paper"]
DepthSource = Literal["measured", "predicted"]
LogitScale = Literal["cosine", "sqrt_head_dim"]
GainParam = Literal["linear", "log"]
Coordinates = Literal["world_hand", "world", "camera", "none"]


# ----------------------------------------------------------------------------- validation
# Every config dataclass checks its fields in __post_init__ (dataclasses.replace re-runs it) with these:
# pure Python, no JAX, so a bad value fails where it is written and names itself, instead of failing as a
# ZeroDivisionError or a broadcast error deep inside a module.


def require(ok: bool, field: str, value: Any, expected: str) -> None:
    """The one config check: ValueError "field: expected EXPECTED, got VALUE" unless ok."""
    if not ok:
        raise ValueError(f"{field}: expected {expected}, got {value!r}")


def is_int(x: Any, low: int = 1) -> bool:
    """An int (NumPy ints too, bools not) >= low."""
    return isinstance(x, numbers.Integral) and not isinstance(x, bool) and x >= low


def is_real(x: Any) -> bool:
    """A finite real number (NaN and inf are refused, bools too)."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)


def is_ints(x: Any, n: int | None = None, low: int = 1) -> bool:
    """A tuple (or list) of ints >= low: of length n, or non-empty when n is None."""
    if not isinstance(x, (tuple, list)) or len(x) != (len(x) if n is None else n) or not x:
        return False
    return all(is_int(v, low) for v in x)


def require_ints(cfg: Any, *names: str, low: int = 1) -> None:
    """Each named field of cfg is an int >= low (sizes: low = 1)."""
    for name in names:
        v = getattr(cfg, name)
        require(is_int(v, low), name, v, "a positive int" if low == 1 else f"an int >= {low}")


def require_literals(cfg: Any) -> None:
    """Each Literal-typed field of the dataclass cfg holds one of its allowed values."""
    for name, allowed in _literal_fields(type(cfg)):
        v = getattr(cfg, name)
        require(v in allowed, name, v, f"one of {list(allowed)}")


@functools.cache
def _literal_fields(cls: type) -> tuple[tuple[str, tuple], ...]:
    hints = typing.get_type_hints(cls)  # once per class: construction stays a few dict lookups
    return tuple(
        (f.name, typing.get_args(hints[f.name]))
        for f in dataclasses.fields(cls)
        if typing.get_origin(hints[f.name]) is Literal
    )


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
    max_depth: float = MAX_DEPTH  # metres; depth beyond is invalid (m = 0)
    # "measured": the sensor's (simulator's) depth; "predicted": the frozen backbone's own metric depth
    # (paper Sec. problem: D* "measured by the sensor or predicted by the same frozen reconstruction model").
    depth_source: DepthSource = "measured"
    # What u encodes (bank.spatial_vector; the geometry ablations): "world_hand", the paper's world point
    # and its E end-effector-relative points; "world", the world point alone; "camera", the point in its
    # own camera's frame alone (SpatialVLA's ego-3D); "none", no geometry (u = 0: appearance only).
    coordinates: Coordinates = "world_hand"
    # k: the backbone's taps arrive on the k-times finer grid (grid_hw * k, tap_tokens per view) and the
    # builder mean-pools each tap k x k onto grid_hw before its projections (issue 38's "2x2-pooled bank":
    # P = 108 cells of 18x24 taps with grid_hw (9, 12)); depth, geometry and attention stay on grid_hw.
    tap_pool: int = 1
    # absent from configs written before they existed: those ran "world_hand", taps on grid_hw
    ADDED_FIELDS: ClassVar[tuple[str, ...]] = ("coordinates", "tap_pool")

    def __post_init__(self):
        require_ints(self, "width", "num_views")
        require_ints(self, "num_anchors", "fourier_bands", low=0)  # E = 0: no hand frames; B = 0: x only
        require(is_ints(self.tap_channels), "tap_channels", self.tap_channels,
                "a non-empty tuple of positive ints (one width per tap)")
        require(is_ints(self.image_hw, 2), "image_hw", self.image_hw, "(H, W) of positive ints")
        # Each grid cell samples one image pixel (geometry.grid_indices), so the grid cannot be finer.
        g, i = self.grid_hw, self.image_hw
        require(is_ints(g, 2) and g[0] <= i[0] and g[1] <= i[1], "grid_hw", g,
                f"(gh, gw) of positive ints, at most image_hw {tuple(i)}")
        # the taps' grid is a grid of the same images, so it cannot be finer than them either
        k = self.tap_pool
        require(is_int(k) and g[0] * k <= i[0] and g[1] * k <= i[1], "tap_pool", k,
                f"a positive int with grid_hw {tuple(g)} x tap_pool at most image_hw {tuple(i)}")
        require(self.geometry_hidden is None or is_int(self.geometry_hidden), "geometry_hidden",
                self.geometry_hidden, "None (= width) or a positive int")
        for name in ("film_init_std", "out_init_std"):
            v = getattr(self, name)
            require(is_real(v) and v >= 0, name, v, "a finite std >= 0")
        require(is_real(self.embed_scale), "embed_scale", self.embed_scale, "a finite float")
        require(is_real(self.max_depth) and self.max_depth > 0, "max_depth", self.max_depth,
                "a finite depth > 0 (metres)")
        require_literals(self)

    @property
    def num_tokens(self) -> int:
        """P: bank tokens (grid cells) per view."""
        return self.grid_hw[0] * self.grid_hw[1]

    @property
    def tap_grid_hw(self) -> tuple[int, int]:
        """The grid the backbone's taps (and its predicted depth) come on: grid_hw x tap_pool."""
        return (self.grid_hw[0] * self.tap_pool, self.grid_hw[1] * self.tap_pool)

    @property
    def tap_tokens(self) -> int:
        """Tokens of each tap per view: (gh k) (gw k); num_tokens when tap_pool is 1."""
        return self.tap_grid_hw[0] * self.tap_grid_hw[1]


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
    logit_scale: LogitScale = "cosine"
    # How the learned gain is stored: "linear" (the paper's: the parameter is g, so Adam moves it by ~lr a
    # step) or "log" (g = exp(s), Swin-v2's logit scale: it moves multiplicatively); clamped either way.
    logit_gain_param: GainParam = "linear"
    # True: the keys read the bank tokens centred over the P cells of each sample and view, the values
    # read them as built, so uniform attention returns their mean (a mean-pooled path that trains W_O from
    # the first step); set bank.center_sample False with it. False: keys and values read the same tokens.
    center_keys: bool = False
    # Weight of an auxiliary training loss that pulls the primary attention onto the instruction's target
    # cells (graft.target_attention_loss; the batch carries them as Observation.oracle_attention, from the
    # privileged target of the demonstrations). 0: the paper's flow loss alone. Evaluation sees no target.
    attention_loss: float = 0.0
    p_drop: float = 0.1  # whole-graft dropout, one draw per sample
    out_init_std: float = 1e-2  # W_O and W_merge init
    mode: Mode = "strict"
    # A geometric logit bias (issue 38, step 2): every view's head h adds -||p_j - q_h||^2 / (2 sigma_h^2)
    # to its logit of cell j, p_j the cell's metric position relative to end effector h mod E
    # (bank.bank_geometry), q_h a query point W_geo LN(H) (zero-initialised: the end effector itself), sigma_h
    # learned in log space from geometric_sigma_init (metres). Invalid-depth cells then get no attention.
    # Not in the paper; False builds no parameter and changes nothing.
    geometric_bias: bool = False
    geometric_sigma_init: float = 0.1
    ADDED_FIELDS: ClassVar[tuple[str, ...]] = ("logit_gain_param", "center_keys", "attention_loss",
                                               "geometric_bias", "geometric_sigma_init")

    def __post_init__(self):
        require(isinstance(self.bank, BankConfig), "bank", self.bank, "a BankConfig")
        require_ints(self, "num_blocks", "host_width")
        d = self.bank.width
        require(is_int(self.num_heads) and d % self.num_heads == 0, "num_heads", self.num_heads,
                f"a positive divisor of width {d}")
        require(self.host_width >= d, "host_width", self.host_width,
                f">= bank.width {d} (a wider host gets bridges; a narrower one is not supported)")
        require(is_real(self.residual_scale), "residual_scale", self.residual_scale, "a finite float")
        # The learned gain is clamped at logit_gain_max (graft.py), so an init above it would start clamped.
        require(is_real(self.logit_gain_max) and self.logit_gain_max > 0, "logit_gain_max",
                self.logit_gain_max, "a finite float > 0")
        require(is_real(self.logit_gain_init) and 0 < self.logit_gain_init <= self.logit_gain_max,
                "logit_gain_init", self.logit_gain_init, f"in (0, logit_gain_max {self.logit_gain_max}]")
        require(isinstance(self.qk_norm, bool), "qk_norm", self.qk_norm, "a bool")
        require(isinstance(self.center_keys, bool), "center_keys", self.center_keys, "a bool")
        require(is_real(self.attention_loss) and self.attention_loss >= 0, "attention_loss",
                self.attention_loss, "a finite weight >= 0")
        # p_drop = 1 would never run the graft; draw_kappa refuses it too.
        require(is_real(self.p_drop) and 0 <= self.p_drop < 1, "p_drop", self.p_drop,
                "a probability in [0, 1)")
        require(is_real(self.out_init_std) and self.out_init_std >= 0, "out_init_std", self.out_init_std,
                "a finite std >= 0")
        require(isinstance(self.geometric_bias, bool), "geometric_bias", self.geometric_bias, "a bool")
        # the bias measures cells from an end effector, so it needs at least one (a wrist anchor)
        require(not self.geometric_bias or self.bank.num_anchors >= 1, "geometric_bias", self.geometric_bias,
                f"False with bank.num_anchors {self.bank.num_anchors} (it needs an end-effector anchor)")
        require(is_real(self.geometric_sigma_init) and self.geometric_sigma_init > 0, "geometric_sigma_init",
                self.geometric_sigma_init, "a finite length > 0 (metres)")
        require_literals(self)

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
    and nested configs): an unknown or a missing field is a ValueError naming it. A field the class lists
    in its ClassVar ADDED_FIELDS (added after checkpoints were written) may be absent: it takes its
    default, which must be the behaviour from before it existed. A field moved into a nested config is in
    its ClassVar MOVED_FIELDS ({old name: "nested.name"}): a dict of the old layout reads into the new one."""
    data = _moved(data, getattr(cls, "MOVED_FIELDS", {}))
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    added = set(getattr(cls, "ADDED_FIELDS", ()))
    unknown, missing = sorted(set(data) - names), sorted(names - set(data) - added)
    if unknown or missing:
        raise ValueError(f"{cls.__name__}: unknown config fields {unknown}, missing config fields {missing}")
    hints = typing.get_type_hints(cls)
    return cls(**{k: _from_json(hints[k], v) for k, v in data.items()})


def _moved(data: Mapping[str, Any], moved: Mapping[str, str]) -> Mapping[str, Any]:
    """data with each old flat field of `moved` put at its nested place (ValueError if both are given)."""
    if not any(k in data for k in moved):
        return data
    out = dict(data)
    for old, path in moved.items():
        if old not in out:
            continue
        parent, leaf = path.split(".")
        nested = out[parent] = dict(out.get(parent) or {})
        if leaf in nested:
            raise ValueError(f"{old}: given both as {old!r} and as {path!r}")
        nested[leaf] = out.pop(old)
    return out


def _from_json(tp: Any, v: Any) -> Any:
    if v is None:
        return None
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) or dataclasses.is_dataclass(origin):
        return config_from_dict(tp if dataclasses.is_dataclass(tp) else origin, v)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            # A Literal arm takes only its own values, so HostConfig.grafted's list goes on to the tuple arm.
            if arg is type(None) or (typing.get_origin(arg) is Literal and v not in typing.get_args(arg)):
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
