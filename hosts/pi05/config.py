"""Host configurations of the pi0.5-like policy and their named registry (``PRESETS``).

A preset is a frozen ``HostConfig``: the two Gemma experts (prefix trunk = expert 0, action expert =
expert 1), the per-view image encoder (a SigLIP stand-in), the token layout of the prefix, the
action chunk, the grafted blocks and the graft's own config. Imports nothing of benchmarks.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from graft_jax.config import GraftConfig, is_ints, require, require_ints, require_literals
from hosts.core.config import Grafted, HostOverrides, check_graft, grafted_blocks, refit_graft
from hosts.core.config import graft_config_for as core_graft_config_for
from hosts.core.encoders import ImageEncoderConfig
from hosts.core.layers import AttentionImpl
from hosts.pi05.gemma import GEMMA_VARIANTS, GemmaConfig


@dataclasses.dataclass(frozen=True)
class HostConfig:
    """One pi0.5-like host. Prefix = [image tokens of each view | instruction tokens | state tokens]."""

    trunk: GemmaConfig
    expert: GemmaConfig
    image: ImageEncoderConfig
    image_hw: tuple[int, int] = (72, 96)
    num_views: int = 3  # openpi order: overhead (base_0), left wrist, right wrist
    vocab_size: int = 512  # embedding rows; the word list and 256 state bins must fit (tokens.py)
    max_text_tokens: int = 16  # instruction tokens (padded with a mask)
    state_dim: int = 8  # one token per state dimension, 256 bins (pi0.5 discrete state)
    action_dim: int = 8
    horizon: int = 16
    grafted: Grafted = "last_third"
    graft: GraftConfig | None = None  # None: the base host (no graft)
    lora_rank: int = 0  # >0: rank-r LoRA adapters on every action-expert einsum
    num_steps: int = 10  # Euler steps of sample_actions (openpi default)
    attention: AttentionImpl = "einsum"  # the joint attention's kernel (hosts.core.layers.attend)
    ADDED_FIELDS: ClassVar[tuple[str, ...]] = ("attention",)  # absent from older configs

    def __post_init__(self):
        for name, cls in (("trunk", GemmaConfig), ("expert", GemmaConfig), ("image", ImageEncoderConfig)):
            require(isinstance(getattr(self, name), cls), name, getattr(self, name), f"a {cls.__name__}")
        t, e = self.trunk, self.expert
        shared = ("depth", "num_heads", "num_kv_heads", "head_dim")  # one joint attention per layer (openpi)
        for name in shared:
            require(getattr(e, name) == getattr(t, name), f"expert.{name}", getattr(e, name),
                    f"the trunk's {name} {getattr(t, name)} (trunk and expert share {', '.join(shared)})")
        require_ints(self, "num_views", "vocab_size", "max_text_tokens", "state_dim", "action_dim", "horizon",
                     "num_steps")
        require_ints(self, "lora_rank", low=0)
        require_literals(self)  # attention
        p = self.image.patch
        require(is_ints(self.image_hw, 2) and self.image_hw[0] % p == 0 and self.image_hw[1] % p == 0,
                "image_hw", self.image_hw, f"(H, W) of positive multiples of image.patch {p}")
        check_graft(self, e.depth, e.width, "expert width")

    @property
    def grafted_blocks(self) -> tuple[int, ...]:
        """Expert blocks that receive H <- H + kappa * Delta before them (default: the last third)."""
        return grafted_blocks(self.grafted, self.expert.depth)

    @property
    def image_tokens(self) -> int:
        return (self.image_hw[0] // self.image.patch) * (self.image_hw[1] // self.image.patch)

    @property
    def prefix_len(self) -> int:
        return self.num_views * self.image_tokens + self.max_text_tokens + self.state_dim

    @property
    def host_width(self) -> int:
        """Width of the states H the graft reads and writes (the action expert's)."""
        return self.expert.width

    def replace(self, **kw) -> HostConfig:
        return dataclasses.replace(self, **kw)

    def refit(self, tap_channels: tuple[int, ...] | None = None, **fields) -> HostConfig:
        """Host fields replaced (and the graft's tap widths, when given), the graft re-derived: the fields
        graft_config_for takes from the host (widths, views, image size, number of grafted blocks) follow
        it, every other graft field is kept. A base host (graft None) takes only the host fields."""
        host = dataclasses.replace(self, graft=None, **fields)
        return host if self.graft is None else host.replace(graft=refit_graft(self.graft, host, tap_channels))


def graft_config_for(
    host: HostConfig,
    tap_channels: tuple[int, ...],
    grid_hw: tuple[int, int] = (18, 24),
    num_heads: int | None = None,
    **kw,
) -> GraftConfig:
    """The graft of a pi0.5 host: injection width = expert width, heads = the expert's (default)."""
    return core_graft_config_for(host, tap_channels, num_heads=num_heads or host.expert.num_heads,
                                 grid_hw=grid_hw, **kw)


_MINI_GEMMA = GemmaConfig(width=128, depth=6, mlp_dim=256, num_heads=4, num_kv_heads=1, head_dim=32)
_MINI = HostConfig(  # 2-core CPU: ~1.6M host params; prefix 3*48 image + 16 text + 8 state = 168 tokens
    trunk=_MINI_GEMMA,
    expert=_MINI_GEMMA,
    image=ImageEncoderConfig(patch=12, width=128, depth=2, mlp_dim=256, num_heads=4),
)
_FULL = HostConfig(  # openpi pi0.5 sizes: Gemma-2B trunk, Gemma-300M expert, So400m-sized encoder; GPU only
    trunk=GEMMA_VARIANTS["gemma_2b"],
    expert=GEMMA_VARIANTS["gemma_300m"],
    image=ImageEncoderConfig(patch=14, width=1152, depth=27, mlp_dim=4304, num_heads=16),
    image_hw=(224, 224),
    vocab_size=257_152,
    max_text_tokens=168,
    state_dim=32,  # 3*256 + 168 + 32 = 968
    action_dim=32,
    horizon=50,
    grafted=(12, 13, 14, 15, 16, 17),
)

# the mini host with a convolutional stem (the same 48 tokens per view): 72x96 -> 36x48 -> 18x24 -> 6x8
_MINI_CONV = _MINI.replace(image=dataclasses.replace(_MINI.image, stem_strides=(2, 2, 3)))
_GPU_GEMMA = GemmaConfig(width=512, depth=12, mlp_dim=2048, num_heads=8, num_kv_heads=1, head_dim=64)
_GPU = HostConfig(  # one GPU, bf16; grafted on blocks 8-11 (the last third)
    trunk=_GPU_GEMMA,
    expert=_GPU_GEMMA,
    image=ImageEncoderConfig(patch=6, width=256, depth=4, mlp_dim=1024, num_heads=8),
    horizon=16,
    # cuDNN's fused attention: on one H100 the batch-128 train step ran 0.151 s against 0.209 s with the
    # einsums (MFU 0.260 against 0.188) and peaked at 42.2 against 67.8 GiB, side by side in one call
    # (benchmarks/results/gpu_h100_b/). Off a GPU it is the einsum kernel, bitwise.
    attention="cudnn",
)
_TINY_GEMMA = GemmaConfig(width=32, depth=3, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16)
_TINY = HostConfig(  # tests only: compiles in seconds; grafted on its last block
    trunk=_TINY_GEMMA,
    expert=_TINY_GEMMA,
    image=ImageEncoderConfig(patch=12, width=32, depth=1, mlp_dim=64, num_heads=2),
    horizon=8,
)

# The one registry of host presets (benchmarks.run.train's `--host`, stored by name in every run's config).
PRESETS: dict[str, HostConfig] = {
    # CPU demo host, grafted on its last 2 of 6 blocks; a 18x24 bank of the in-project backbone's taps.
    "pi05_mini": _MINI.replace(graft=graft_config_for(_MINI, tap_channels=(96,) * 4)),  # MiniRecon vit taps
    "pi05_mini_base": _MINI,  # the same host without a graft (the baseline of every ablation)
    "pi05_mini_conv": _MINI_CONV.replace(graft=graft_config_for(_MINI_CONV, tap_channels=(96,) * 4)),
    "pi05_mini_conv_base": _MINI_CONV,
    # openpi's pi0.5 (3.3B) with the paper's graft on blocks 12-17 (DA3-Giant taps, 4 x 1536 channels).
    "pi05_full": _FULL.replace(graft=graft_config_for(_FULL, tap_channels=(1536,) * 4)),
    "pi05_full_base": _FULL,
    # the training sizes of benchmarks.run.train: tests (tiny) and one GPU (width 512, 12 blocks)
    "pi05_tiny": _TINY.replace(graft=graft_config_for(_TINY, tap_channels=(16,) * 2, num_heads=2)),
    "pi05_tiny_base": _TINY,
    "pi05_gpu": _GPU.replace(graft=graft_config_for(_GPU, tap_channels=(96,) * 4)),
    "pi05_gpu_base": _GPU,
}


def get_preset(name: str, overrides: HostOverrides | None = None) -> HostConfig:
    """PRESETS[name] (a ValueError naming `host` for another name), with `overrides` applied."""
    if name not in PRESETS:
        raise ValueError(f"host: unknown preset {name!r}; known: {sorted(PRESETS)}")
    return PRESETS[name] if overrides is None else overrides.apply(PRESETS[name])
