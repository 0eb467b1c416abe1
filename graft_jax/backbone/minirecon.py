"""MiniRecon: the small frozen reconstruction model of this project (stand-in for DA3 / VGGT).

Two architectures share one DPT-style depth head, so the backbone-swap ablation changes only the
encoder: `vit` (patch-4 ViT: 72x96 images -> the paper's 18x24 grid, taps at 4 of its blocks, as
DA3 taps 4 of its layers) and `conv` (a 4-stage convolutional pyramid, strides 2..16, each
stage resized to the grid). Depth is metric, in metres, on the grid: exp of a clipped log-depth.

Trained by `benchmarks/run/train_backbone.py`; `load_backbone(dir)` restores a checkpoint (config
JSON + orbax params), `load_backbone("random:dir")` builds its architecture at a fixed random init.
Must not import hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx
from jaxtyping import Array, Float

from graft_jax.config import is_ints, is_real, require, require_ints, require_literals
from graft_jax.contract import MAX_DEPTH
from graft_jax.nnx_utils import on_this_device, per_sample_on_cpu

Arch = Literal["vit", "conv"]


@dataclasses.dataclass(frozen=True)
class MiniReconConfig:
    """Architecture of a MiniRecon; stored as JSON next to every checkpoint."""

    arch: Arch = "vit"
    image_hw: tuple[int, int] = (72, 96)
    patch: int = 4  # grid stride: 72x96 / 4 = 18x24 (P = 432)
    width: int = 96  # vit: token width
    num_blocks: int = 6  # vit: transformer blocks
    num_heads: int = 4
    mlp_ratio: int = 4
    tap_layers: tuple[int, ...] = (2, 3, 4, 5)  # vit: 0-based block outputs; conv: stage ids
    conv_channels: tuple[int, ...] = (32, 64, 96, 128)  # conv: stage i has stride 2 ** (i + 1)
    conv_blocks: int = 2  # conv: residual blocks per stage
    head_width: int = 64
    min_depth: float = 0.02  # metres; the output is clipped to [min_depth, max_depth]
    max_depth: float = MAX_DEPTH
    init_depth: float = 0.6  # metres: prediction at initialisation (bias of the log-depth output)

    def __post_init__(self):
        require_literals(self)
        require_ints(self, "patch", "width", "num_blocks", "num_heads", "mlp_ratio", "conv_blocks",
                     "head_width")
        require(is_ints(self.image_hw, 2) and self.image_hw[0] % self.patch == 0
                and self.image_hw[1] % self.patch == 0, "image_hw", self.image_hw,
                f"(H, W) of positive multiples of patch {self.patch}")
        require(is_ints(self.conv_channels), "conv_channels", self.conv_channels,
                "a non-empty tuple of positive ints")
        n = self.num_blocks if self.arch == "vit" else len(self.conv_channels)
        t = self.tap_layers
        require(is_ints(t, low=0) and list(t) == sorted(set(t)) and t[-1] < n, "tap_layers", t,
                f"a non-empty, strictly increasing tuple of ids in [0, {n}) for arch {self.arch!r}")
        require(self.width % self.num_heads == 0, "num_heads", self.num_heads,
                f"a positive divisor of width {self.width}")
        require(self.arch != "conv" or 2 ** len(self.conv_channels) >= self.patch, "conv_channels",
                self.conv_channels, f"enough stages for the deepest one's stride to reach patch {self.patch}")
        require(is_real(self.min_depth) and self.min_depth > 0, "min_depth", self.min_depth, "metres > 0")
        require(is_real(self.max_depth) and self.max_depth > self.min_depth, "max_depth", self.max_depth,
                f"metres > min_depth {self.min_depth}")
        lo, hi = self.min_depth, self.max_depth
        require(is_real(self.init_depth) and lo <= self.init_depth <= hi, "init_depth", self.init_depth,
                f"metres in [min_depth {lo}, max_depth {hi}]")

    @property
    def grid_hw(self) -> tuple[int, int]:
        return (self.image_hw[0] // self.patch, self.image_hw[1] // self.patch)

    @property
    def tap_channels(self) -> tuple[int, ...]:
        if self.arch == "vit":
            return (self.width,) * len(self.tap_layers)
        return tuple(self.conv_channels[i] for i in self.tap_layers)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))

    @classmethod
    def from_json(cls, text: str) -> MiniReconConfig:
        d = json.loads(text)
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


PRESETS: dict[str, MiniReconConfig] = {
    "vit": MiniReconConfig(),  # 1.35 M params, taps 4 x 96: the GPU backbone
    "conv": MiniReconConfig(arch="conv", tap_layers=(0, 1, 2, 3)),  # 1.9 M params: its backbone-swap variant
    # the CPU demo's backbone (benchmarks/assets/minirecon_cpu): taps 4 x 64, 0.39 M params
    "vit_cpu": MiniReconConfig(width=64, num_blocks=4, num_heads=4, tap_layers=(0, 1, 2, 3), head_width=32),
    # the CPU backbone-swap variant, taps 24/48/64/96
    "conv_cpu": MiniReconConfig(arch="conv", conv_channels=(24, 48, 64, 96), conv_blocks=1,
                                tap_layers=(0, 1, 2, 3), head_width=32),
}


def check_images(images, image_hw: tuple[int, int]) -> None:
    """Refuse bad images before jit: shape [..., H, W, 3], floating, values in [-1, 1]."""
    shape = tuple(np.shape(images))
    if len(shape) < 3 or shape[-3:] != (*image_hw, 3):
        raise ValueError(f"images: expected shape [..., {image_hw[0]}, {image_hw[1]}, 3], got {shape}")
    if not jnp.issubdtype(images.dtype, jnp.floating):
        raise ValueError(f"images: expected float in [-1, 1] (openpi convention), got dtype {images.dtype}")
    if not isinstance(images, jax.core.Tracer):
        a = np.asarray(images, np.float32)
        if not np.all(np.isfinite(a)) or a.min(initial=0.0) < -1.001 or a.max(initial=0.0) > 1.001:
            raise ValueError(
                f"images: expected finite values in [-1, 1], got [{np.nanmin(a):.3g}, {np.nanmax(a):.3g}]"
            )


class MiniRecon(nnx.Module):
    """Frozen reconstruction model: taps on the grid and metric depth (the Backbone protocol)."""

    def __init__(self, cfg: MiniReconConfig, *, rngs: nnx.Rngs, dtype=jnp.float32, param_dtype=jnp.float32):
        self.cfg = cfg
        self.tap_layers = cfg.tap_layers
        self.tap_channels = cfg.tap_channels
        self.grid_hw = cfg.grid_hw
        kw = dict(rngs=rngs, dtype=dtype, param_dtype=param_dtype)
        self.encoder = _ViT(cfg, **kw) if cfg.arch == "vit" else _ConvPyramid(cfg, **kw)
        self.head = _DPTHead(cfg, **kw)

    def taps(self, images: Float[Array, "... h w 3"]) -> tuple[Float[Array, "... p c"], ...]:
        lead, x = self._flatten(images)
        return tuple(t.reshape(*lead, *t.shape[1:]) for t in self.encoder(x))

    def log_depth(self, images: Float[Array, "... h w 3"]) -> Float[Array, "... gh gw"]:
        """Unclipped log of metric depth (the training target space)."""
        lead, x = self._flatten(images)
        return self.head(self.encoder(x)).reshape(*lead, *self.grid_hw)

    def depth(self, images: Float[Array, "... h w 3"]) -> Float[Array, "... gh gw"]:
        return self.depth_from_log(self.log_depth(images))

    def taps_and_depth(self, images: Float[Array, "... h w 3"]):
        """Both outputs from one encoder pass: (taps, depth [..., gh, gw] metres)."""
        lead, x = self._flatten(images)
        taps = self.encoder(x)
        depth = self.depth_from_log(self.head(taps).reshape(*lead, *self.grid_hw))
        return tuple(t.reshape(*lead, *t.shape[1:]) for t in taps), depth

    def depth_from_log(self, log_depth: Array) -> Array:
        # clip keeps the depth finite and positive for any input (the bank masks <= 0 and > max).
        lo, hi = math.log(self.cfg.min_depth), math.log(self.cfg.max_depth)
        return jnp.exp(jnp.clip(log_depth.astype(jnp.float32), lo, hi))

    def _flatten(self, images):
        check_images(images, self.cfg.image_hw)
        lead = images.shape[:-3]
        return lead, images.reshape(-1, *images.shape[-3:])


def save_backbone(directory: str | Path, model: MiniRecon, *, metadata: dict | None = None) -> Path:
    """Write config.json (config + metadata) and the orbax params of `model` under `directory`."""
    directory = Path(directory).absolute()
    directory.mkdir(parents=True, exist_ok=True)
    meta = {"config": json.loads(model.cfg.to_json()), **(metadata or {})}
    (directory / "config.json").write_text(json.dumps(meta, indent=2))
    params = nnx.to_pure_dict(nnx.state(model, nnx.Param))
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(directory / "params", params, force=True)
    ckptr.wait_until_finished()
    return directory


RANDOM = "random:"  # load_backbone("random:DIR"): DIR's architecture at a fixed random init
RANDOM_SEED = 0


def load_backbone(directory: str | Path, *, dtype=jnp.float32) -> MiniRecon:
    """Restore a MiniRecon written by `save_backbone` (strict: shapes must match the config).

    "random:DIR" (a string): the architecture of DIR's config.json with the parameters
    MiniRecon(cfg, rngs=nnx.Rngs(RANDOM_SEED)) draws (threefry keys: bitwise the same on every load), frozen
    like any backbone; DIR's params are not read (benchmarks.run.train_backbone starts from this init at its
    default seed 0). The backbone-swap ablation's arm "the same architecture frozen at random init": is it
    the geometry or the features? A run stores this string as its backbone, so evaluation loads the same
    weights again.
    """
    if isinstance(directory, str) and directory.startswith(RANDOM):
        cfg = _read_config(Path(directory[len(RANDOM):]).absolute(), repr(directory), need_params=False)
        # eager, not under jit: jitted initializers draw other (equally valid) values, and this keeps the
        # arm's weights those of a plain MiniRecon(cfg, rngs=nnx.Rngs(0)) (and took half the time, 19 s
        # against 40 s on one loaded CPU core)
        return MiniRecon(cfg, rngs=nnx.Rngs(RANDOM_SEED), dtype=dtype)
    directory = Path(directory).absolute()
    cfg = _read_config(directory, str(directory), need_params=True)
    abstract = nnx.eval_shape(lambda: MiniRecon(cfg, rngs=nnx.Rngs(0), dtype=dtype))
    graphdef, state = nnx.split(abstract)
    target = on_this_device(nnx.to_pure_dict(state))  # not the saver's device (cpu:0 on a GPU machine)
    restored = ocp.StandardCheckpointer().restore(directory / "params", target)
    nnx.replace_by_pure_dict(state, restored)
    return nnx.merge(graphdef, state)


def _read_config(directory: Path, spec: str, need_params: bool) -> MiniReconConfig:
    has_params = (directory / "params").is_dir() or not need_params
    if not (directory / "config.json").is_file() or not has_params:
        want = "config.json and params/" if need_params else f"config.json (the architecture) in {directory}"
        raise ValueError(f"checkpoint dir {spec}: expected {want} (from save_backbone)")
    cfg_dict = json.loads((directory / "config.json").read_text())["config"]
    return MiniReconConfig.from_json(json.dumps(cfg_dict))


# ----------------------------------------------------------------------------- encoders and head


class _Block(nnx.Module):
    """Pre-LN transformer block (ViT)."""

    def __init__(self, cfg: MiniReconConfig, *, rngs, dtype, param_dtype):
        kw = dict(rngs=rngs, dtype=dtype, param_dtype=param_dtype)
        d = cfg.width
        self.heads = cfg.num_heads
        self.ln1 = nnx.LayerNorm(d, **kw)
        self.qkv = nnx.Linear(d, 3 * d, **kw)
        self.out = nnx.Linear(d, d, **kw)
        self.ln2 = nnx.LayerNorm(d, **kw)
        self.fc1 = nnx.Linear(d, cfg.mlp_ratio * d, **kw)
        self.fc2 = nnx.Linear(cfg.mlp_ratio * d, d, **kw)

    def __call__(self, x):
        n, p, d = x.shape
        q, k, v = jnp.split(self.qkv(self.ln1(x)).reshape(n, p, 3 * self.heads, d // self.heads), 3, axis=2)
        # one image at a time on the CPU: its [heads, P, P] logits stay in cache (2x faster taps)
        x = x + self.out(per_sample_on_cpu(jax.nn.dot_product_attention, q, k, v).reshape(n, p, d))
        return x + self.fc2(jax.nn.gelu(self.fc1(self.ln2(x))))


class _ViT(nnx.Module):
    def __init__(self, cfg: MiniReconConfig, *, rngs, dtype, param_dtype):
        kw = dict(rngs=rngs, dtype=dtype, param_dtype=param_dtype)
        p = cfg.patch
        self.tap_layers = cfg.tap_layers
        self.embed = nnx.Conv(3, cfg.width, (p, p), strides=(p, p), padding="VALID", **kw)
        num_cells = cfg.grid_hw[0] * cfg.grid_hw[1]
        self.pos = nnx.Param(0.02 * jax.random.normal(rngs.params(), (num_cells, cfg.width), param_dtype))
        # blocks after the deepest tap would never be read
        self.blocks = nnx.List([_Block(cfg, **kw) for _ in range(cfg.tap_layers[-1] + 1)])

    def __call__(self, x) -> list:
        h = self.embed(x)
        h = h.reshape(h.shape[0], -1, h.shape[-1]) + self.pos[...]
        taps = []
        for i, block in enumerate(self.blocks):
            h = block(h)
            if i in self.tap_layers:
                taps.append(h)
        return taps


class _ConvPyramid(nnx.Module):
    """4 stages of stride-2 conv + residual blocks; each tapped stage is resized to the grid."""

    def __init__(self, cfg: MiniReconConfig, *, rngs, dtype, param_dtype):
        kw = dict(rngs=rngs, dtype=dtype, param_dtype=param_dtype)
        self.tap_layers = cfg.tap_layers
        self.grid_hw = cfg.grid_hw
        chans = (3, *cfg.conv_channels)
        self.down = nnx.List([nnx.Conv(chans[i], chans[i + 1], (3, 3), strides=(2, 2), **kw)
                              for i in range(len(cfg.conv_channels))])
        self.blocks = nnx.List([
            nnx.List([_ResConv(c, **kw) for _ in range(cfg.conv_blocks)]) for c in cfg.conv_channels
        ])

    def __call__(self, x) -> list:
        taps = []
        for i, (down, blocks) in enumerate(zip(self.down, self.blocks, strict=True)):
            x = jax.nn.gelu(down(x))
            for block in blocks:
                x = block(x)
            if i in self.tap_layers:
                t = jax.image.resize(x, (x.shape[0], *self.grid_hw, x.shape[-1]), "linear")
                taps.append(t.reshape(t.shape[0], -1, t.shape[-1]))
        return taps


class _ResConv(nnx.Module):
    """Residual conv unit (DPT's RCU, with a LayerNorm in front for the encoder)."""

    def __init__(self, c: int, *, rngs, dtype, param_dtype, norm: bool = True):
        kw = dict(rngs=rngs, dtype=dtype, param_dtype=param_dtype)
        self.norm = nnx.LayerNorm(c, **kw) if norm else None
        self.c1 = nnx.Conv(c, c, (3, 3), **kw)
        self.c2 = nnx.Conv(c, c, (3, 3), **kw)

    def __call__(self, x):
        h = self.norm(x) if self.norm is not None else x
        return x + self.c2(jax.nn.gelu(self.c1(jax.nn.gelu(h))))


class _DPTHead(nnx.Module):
    """DPT-style light head at grid resolution: reassemble each tap (LN + projection), fuse deep
    to shallow with residual conv units, predict log depth."""

    def __init__(self, cfg: MiniReconConfig, *, rngs, dtype, param_dtype):
        kw = dict(rngs=rngs, dtype=dtype, param_dtype=param_dtype)
        hw = cfg.head_width
        self.grid_hw = cfg.grid_hw
        self.norms = nnx.List([nnx.LayerNorm(c, **kw) for c in cfg.tap_channels])
        self.projs = nnx.List([nnx.Linear(c, hw, **kw) for c in cfg.tap_channels])
        self.units = nnx.List([_ResConv(hw, norm=False, **kw) for _ in cfg.tap_channels])
        self.fuse = nnx.List([_ResConv(hw, norm=False, **kw) for _ in cfg.tap_channels])
        self.out1 = nnx.Conv(hw, hw // 2, (3, 3), **kw)
        # small output init: the prediction starts near init_depth everywhere
        self.out2 = nnx.Conv(hw // 2, 1, (1, 1), kernel_init=nnx.initializers.normal(1e-2), **kw)
        self.bias = math.log(cfg.init_depth)

    def __call__(self, taps: list):
        gh, gw = self.grid_hw
        f = None
        for i in reversed(range(len(taps))):
            r = self.projs[i](self.norms[i](taps[i])).reshape(-1, gh, gw, self.projs[i].out_features)
            r = self.units[i](r)
            f = self.fuse[i](r if f is None else f + r)
        return self.out2(jax.nn.gelu(self.out1(f)))[..., 0].astype(jnp.float32) + self.bias
