"""Configurations of the DiT-style action expert and their named registry (``PRESETS``).

A preset is a frozen ``DiTConfig``: the DiT blocks (width, depth, heads, MLP), the per-view image encoder
of its observation encoder (hosts.core.encoders, the pi05 host's SigLIP stand-in), the token layout, the
action chunk, the grafted blocks and the graft's own config. Sizes of the full presets:

* ``dit_fastwam``: the paper's Fast-WAM host (appendix "Reference graft configurations", Fast-WAM-RoboTwin):
  a 30-block ActionDiT grafted on blocks 20-29 (its last third) with no bridges, so its blocks are the
  injection width d = 1024 (Table param-cost: bridges "--"); 32 absolute-joint actions of RoboTwin's
  14-joint arms; DA3 taps (4 x 1536) on an 18 x 24 grid. Heads 16 (head dim 64) and MLP 4d are DiT's
  (Peebles & Xie 2023) conventions, not given by the paper.
* ``dit_wide_full``: a host wider than the injection, attached through the graft's linear bridges as the
  paper's LingBot-VA is: width 3072, the value the paper's bridge count fixes (10 blocks x 2 x 3072 x
  1024 = 62.9M, Table param-cost); 30 blocks grafted on their last 10, as Fast-WAM.
Imports nothing of benchmarks.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, Literal

from graft_jax.config import GraftConfig, require, require_ints, require_literals
from hosts.core.config import Grafted, HostOverrides, check_graft, grafted_blocks, refit_graft
from hosts.core.config import graft_config_for as core_graft_config_for
from hosts.core.encoders import ImageEncoderConfig
from hosts.core.layers import AttentionImpl


@dataclasses.dataclass(frozen=True)
class DiTConfig:
    """One DiT action expert. Observation tokens = [image tokens of each view | instruction | state]."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    image: ImageEncoderConfig
    image_hw: tuple[int, int] = (72, 96)
    num_views: int = 3  # openpi order: overhead, left wrist, right wrist
    vocab_size: int = 512  # instruction word ids (hosts.core.encoders.tokenize)
    max_text_tokens: int = 16
    state_dim: int = 8  # one linear state token
    action_dim: int = 8
    horizon: int = 16
    grafted: Grafted = "last_third"
    graft: GraftConfig | None = None  # None: the base host (no graft)
    lora_rank: int = 0  # >0: rank-r LoRA adapters on every block's attention and MLP projections
    num_steps: int = 10  # Euler steps of sample_actions
    # privileged inputs of the oracle ablations (hosts.core.model.Observation): "attention" feeds the graft
    # the target's cells as its primary attention; "token" appends one observation token of the true
    # target offsets (hosts.core.model.oracle_features)
    oracle: Literal["none", "attention", "token"] = "none"
    # "attention" only: the share of the mass on the target's cells, the rest uniform over every cell
    # (1: perfect selection; below it, a selection as sharp as a taught one, and never wrong)
    oracle_mass: float = 1.0
    attention: AttentionImpl = "einsum"  # self- and cross-attention's kernel (hosts.core.layers.attend)
    ADDED_FIELDS: ClassVar[tuple[str, ...]] = ("oracle", "oracle_mass", "attention")  # not in old configs

    def __post_init__(self):
        require(isinstance(self.image, ImageEncoderConfig), "image", self.image, "an ImageEncoderConfig")
        require_ints(self, "width", "depth", "mlp_dim", "num_heads", "num_views", "vocab_size",
                     "max_text_tokens", "state_dim", "action_dim", "horizon", "num_steps")
        require_ints(self, "lora_rank", low=0)
        require(self.width % self.num_heads == 0, "num_heads", self.num_heads,
                f"a positive divisor of width {self.width}")
        p = self.image.patch
        require(isinstance(self.image_hw, (tuple, list)) and len(self.image_hw) == 2
                and all(isinstance(x, int) and x > 0 and x % p == 0 for x in self.image_hw),
                "image_hw", self.image_hw, f"(H, W) of positive multiples of image.patch {p}")
        check_graft(self, self.depth, self.width, "DiT width")
        require_literals(self)  # oracle, attention
        require(isinstance(self.oracle_mass, (int, float)) and 0.0 < self.oracle_mass <= 1.0, "oracle_mass",
                self.oracle_mass, "a fraction in (0, 1]")

    @property
    def grafted_blocks(self) -> tuple[int, ...]:
        return grafted_blocks(self.grafted, self.depth)

    @property
    def host_width(self) -> int:
        return self.width

    @property
    def image_tokens(self) -> int:
        return (self.image_hw[0] // self.image.patch) * (self.image_hw[1] // self.image.patch)

    @property
    def obs_len(self) -> int:
        return self.num_views * self.image_tokens + self.max_text_tokens + 1 + (self.oracle == "token")

    def replace(self, **kw) -> DiTConfig:
        return dataclasses.replace(self, **kw)

    def refit(self, tap_channels: tuple[int, ...] | None = None, **fields) -> DiTConfig:
        """Host fields replaced, the graft re-derived (hosts.core.config.refit_graft)."""
        host = dataclasses.replace(self, graft=None, **fields)
        return host if self.graft is None else host.replace(graft=refit_graft(self.graft, host, tap_channels))


def graft_config_for(host: DiTConfig, tap_channels: tuple[int, ...], num_heads: int | None = None,
                     width: int | None = None, **kw) -> GraftConfig:
    """The graft of a DiT host; width < host.width attaches it through linear bridges."""
    return core_graft_config_for(host, tap_channels, num_heads=num_heads or host.num_heads, width=width, **kw)


_MINI_IMAGE = ImageEncoderConfig(patch=12, width=128, depth=2, mlp_dim=256, num_heads=4)  # 48 tokens a view
_MINI = DiTConfig(width=128, depth=6, mlp_dim=512, num_heads=4, image=_MINI_IMAGE)
# twice the injection width: the graft (d = 128, as dit_mini's) goes through bridges
_MINI_WIDE = DiTConfig(width=256, depth=6, mlp_dim=1024, num_heads=8, image=_MINI_IMAGE)
_TINY = DiTConfig(  # tests only: compiles in seconds; grafted on its last block
    width=32, depth=3, mlp_dim=64, num_heads=2,
    image=ImageEncoderConfig(patch=12, width=32, depth=1, mlp_dim=64, num_heads=2), horizon=8,
)
_TINY_WIDE = _TINY.replace(width=64, mlp_dim=128)
_GPU = DiTConfig(width=512, depth=12, mlp_dim=2048, num_heads=8,
                 image=ImageEncoderConfig(patch=6, width=256, depth=4, mlp_dim=1024, num_heads=8))
_FULL_IMAGE = ImageEncoderConfig(patch=14, width=1152, depth=27, mlp_dim=4304, num_heads=16)  # So400m sizes
_FASTWAM = DiTConfig(width=1024, depth=30, mlp_dim=4096, num_heads=16, image=_FULL_IMAGE, image_hw=(224, 224),
                     vocab_size=257_152, max_text_tokens=168, state_dim=14, action_dim=14, horizon=32)
_WIDE_FULL = _FASTWAM.replace(width=3072, mlp_dim=4 * 3072, num_heads=24)
_MINI_TAPS, _FULL_TAPS = (96,) * 4, (1536,) * 4  # MiniRecon's taps; DA3-Giant's

PRESETS: dict[str, DiTConfig] = {
    # CPU sizes, grafted on blocks 4-5 with the pi05_mini graft's bank (18x24 grid of MiniRecon taps)
    "dit_mini": _MINI.replace(graft=graft_config_for(_MINI, _MINI_TAPS)),
    "dit_mini_base": _MINI,
    "dit_mini_wide": _MINI_WIDE.replace(
        graft=graft_config_for(_MINI_WIDE, _MINI_TAPS, num_heads=4, width=128)),
    "dit_mini_wide_base": _MINI_WIDE,
    "dit_tiny": _TINY.replace(graft=graft_config_for(_TINY, (16,) * 2)),
    "dit_tiny_base": _TINY,
    "dit_tiny_wide": _TINY_WIDE.replace(
        graft=graft_config_for(_TINY_WIDE, (16,) * 2, num_heads=2, width=32)),
    "dit_tiny_wide_base": _TINY_WIDE,
    "dit_gpu": _GPU.replace(graft=graft_config_for(_GPU, _MINI_TAPS)),
    "dit_gpu_base": _GPU,
    # full sizes (jax.eval_shape counts; the module docstring says where each number comes from)
    # the paper's graft on every host: 8 heads at d = 1024 (graft_jax.config.GraftConfig)
    "dit_fastwam": _FASTWAM.replace(graft=graft_config_for(_FASTWAM, _FULL_TAPS, num_heads=8)),
    "dit_fastwam_base": _FASTWAM,
    "dit_wide_full": _WIDE_FULL.replace(
        graft=graft_config_for(_WIDE_FULL, _FULL_TAPS, num_heads=8, width=1024)),
    "dit_wide_full_base": _WIDE_FULL,
}


def get_preset(name: str, overrides: HostOverrides | None = None) -> DiTConfig:
    """PRESETS[name] (a ValueError naming `host` for another name), with `overrides` applied."""
    if name not in PRESETS:
        raise ValueError(f"host: unknown preset {name!r}; known: {sorted(PRESETS)}")
    return PRESETS[name] if overrides is None else overrides.apply(PRESETS[name])
