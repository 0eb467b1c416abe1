"""Host configurations of the pi0.5-like policy and their named registry (``PRESETS``).

A preset is a frozen ``HostConfig``: the two Gemma experts (prefix trunk = expert 0, action expert =
expert 1), the per-view image encoder (a SigLIP stand-in), the token layout of the prefix, the
action chunk, the grafted blocks and the graft's own config. Imports nothing of benchmarks.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, Literal

import numpy as np

from graft_jax.config import BankConfig, GraftConfig, is_int, is_ints, require, require_ints
from hosts.pi05.gemma import GEMMA_VARIANTS, GemmaConfig

Grafted = Literal["last_third", "all"] | tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class ImageEncoderConfig:
    """Patchify + pre-LN transformer per view (shared weights across views), projected to the trunk.

    stem_strides: () patchifies linearly (SigLIP's). Otherwise a convolutional stem (Xiao et al. 2021,
    "Early convolutions help transformers see better"): one 3x3 conv + GELU per stride, channels
    doubling up to `width` at the last, whose strides multiply to `patch`; the same tokens come out.
    Measured by benchmarks.localization_probe (touch_top, 256 scenes, 600 steps, one seed): the box top
    placed to 3.20 cm held-out with the conv stem, 3.66 cm with patchify (benchmarks/results/).
    """

    patch: int
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    stem_strides: tuple[int, ...] = ()
    # absent from configs written before it existed (the shipped base): those are linear patchify
    ADDED_FIELDS: ClassVar[tuple[str, ...]] = ("stem_strides",)

    def __post_init__(self):
        require_ints(self, "patch", "width", "depth", "mlp_dim", "num_heads")
        s = self.stem_strides
        ok = (isinstance(s, (tuple, list)) and len(s) == 0) or (is_ints(s) and int(np.prod(s)) == self.patch)
        require(ok, "stem_strides", s, f"() or positive strides whose product is patch {self.patch}")
        require(self.width % 2 ** max(len(s) - 1, 0) == 0, "stem_strides", s,
                f"no more strides than width {self.width} halves into (stem channels double per stride)")
        # head dim = width / num_heads (encoders.py)
        require(self.width % self.num_heads == 0, "num_heads", self.num_heads,
                f"a positive divisor of width {self.width}")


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
        p = self.image.patch
        require(is_ints(self.image_hw, 2) and self.image_hw[0] % p == 0 and self.image_hw[1] % p == 0,
                "image_hw", self.image_hw, f"(H, W) of positive multiples of image.patch {p}")
        L, gr = e.depth, self.grafted
        ok = (gr in ("last_third", "all") if isinstance(gr, str)
              else is_ints(gr, low=0) and list(gr) == sorted(set(gr)) and gr[-1] < L)
        require(ok, "grafted", gr, f"'last_third', 'all' or increasing, distinct block ids in [0, {L})")
        blocks = self.grafted_blocks
        if self.graft is not None:
            g = self.graft
            require(isinstance(g, GraftConfig), "graft", g, "None (the base host) or a GraftConfig")
            require(g.num_blocks == len(blocks), "graft.num_blocks", g.num_blocks,
                    f"the number of grafted blocks {blocks}")
            require(g.host_width == e.width, "graft.host_width", g.host_width, f"the expert width {e.width}")
            require(g.num_views == self.num_views, "graft.num_views", g.num_views,
                    f"the host's num_views {self.num_views}")

    @property
    def grafted_blocks(self) -> tuple[int, ...]:
        """Expert blocks that receive H <- H + kappa * Delta before them (default: the last third)."""
        L = self.expert.depth
        if self.grafted == "last_third":
            return tuple(range(L - L // 3, L))
        if self.grafted == "all":
            return tuple(range(L))
        return tuple(self.grafted)

    @property
    def image_tokens(self) -> int:
        return (self.image_hw[0] // self.image.patch) * (self.image_hw[1] // self.image.patch)

    @property
    def prefix_len(self) -> int:
        return self.num_views * self.image_tokens + self.max_text_tokens + self.state_dim

    def replace(self, **kw) -> HostConfig:
        return dataclasses.replace(self, **kw)


def graft_config_for(
    host: HostConfig,
    tap_channels: tuple[int, ...],
    grid_hw: tuple[int, int] = (18, 24),
    num_heads: int | None = None,
    **kw,
) -> GraftConfig:
    """The graft of a host: injection width = expert width, M = number of grafted blocks."""
    e = host.expert
    bank = BankConfig(
        width=e.width, tap_channels=tuple(tap_channels), grid_hw=grid_hw, num_views=host.num_views,
        image_hw=host.image_hw,  # K and the depth grid refer to the host's own image size
    )
    return GraftConfig(
        bank=bank,
        num_blocks=len(host.grafted_blocks),
        host_width=e.width,
        num_heads=num_heads or e.num_heads,
        **kw,
    )


def refit(cfg: HostConfig, tap_channels: tuple[int, ...] | None = None, **fields) -> HostConfig:
    """cfg with host fields replaced (and the graft's tap widths, when given), its graft re-derived: the
    fields graft_config_for takes from the host (widths, views, image size, number of grafted blocks)
    follow it, every other graft field is kept. A base host (graft None) takes only the host fields."""
    host = dataclasses.replace(cfg, graft=None, **fields)
    g = cfg.graft
    if g is None:
        return host
    e = host.expert
    bank = dataclasses.replace(
        g.bank, width=e.width, num_views=host.num_views, image_hw=host.image_hw,
        tap_channels=g.bank.tap_channels if tap_channels is None else tuple(tap_channels),
    )
    return host.replace(graft=dataclasses.replace(g, bank=bank, num_blocks=len(host.grafted_blocks),
                                                  host_width=e.width))


@dataclasses.dataclass(frozen=True)
class HostOverrides:
    """Fields of a host preset that a run replaces; None keeps the preset's (benchmarks.train:
    ``--host-overrides.horizon 8``, ``--host-overrides.stem-strides 2 2 3``). The graft follows (refit)."""

    horizon: int | None = None
    num_steps: int | None = None  # Euler steps of sample_actions
    grafted: Grafted | None = None
    stem_strides: tuple[int, ...] | None = None  # image.stem_strides: () patchifies

    def __post_init__(self):
        for name in ("horizon", "num_steps"):
            v = getattr(self, name)
            require(v is None or is_int(v), name, v, "None (the preset's) or a positive int")

    def apply(self, cfg: HostConfig) -> HostConfig:
        """cfg with every set field replaced (HostConfig's own checks name a value that does not fit)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields = {k: v for k, v in fields.items() if v is not None}
        if "stem_strides" in fields:
            fields["image"] = dataclasses.replace(cfg.image, stem_strides=fields.pop("stem_strides"))
        return refit(cfg, **fields) if fields else cfg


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
)
_TINY_GEMMA = GemmaConfig(width=32, depth=3, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16)
_TINY = HostConfig(  # tests only: compiles in seconds; grafted on its last block
    trunk=_TINY_GEMMA,
    expert=_TINY_GEMMA,
    image=ImageEncoderConfig(patch=12, width=32, depth=1, mlp_dim=64, num_heads=2),
    horizon=8,
)

# The one registry of host presets (benchmarks.train's `--host`, stored by name in every run's config).
PRESETS: dict[str, HostConfig] = {
    # CPU demo host, grafted on its last 2 of 6 blocks; a 18x24 bank of the in-project backbone's taps.
    "pi05_mini": _MINI.replace(graft=graft_config_for(_MINI, tap_channels=(96,) * 4)),  # MiniRecon vit taps
    "pi05_mini_base": _MINI,  # the same host without a graft (the baseline of every ablation)
    "pi05_mini_conv": _MINI_CONV.replace(graft=graft_config_for(_MINI_CONV, tap_channels=(96,) * 4)),
    "pi05_mini_conv_base": _MINI_CONV,
    # openpi's pi0.5 (3.3B) with the paper's graft on blocks 12-17 (DA3-Giant taps, 4 x 1536 channels).
    "pi05_full": _FULL.replace(graft=graft_config_for(_FULL, tap_channels=(1536,) * 4)),
    "pi05_full_base": _FULL,
    # the training sizes of benchmarks.train: tests (tiny) and one GPU (width 512, 12 blocks)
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
