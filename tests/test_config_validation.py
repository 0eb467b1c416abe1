"""Every config dataclass refuses a bad value at construction, naming the field (issue 14, item 1).

One table: (constructor, field). Each bad value must be a ValueError "field: expected ..., got ...", raised
by the config's __post_init__ (dataclasses.replace re-runs it), not an error deep inside a module. Then
every registered preset must still construct and round-trip through config_to_dict / config_from_dict.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re

import pytest

import benchmarks.run.train as T
import benchmarks.run.train_backbone as TB
import hosts
from graft_jax import config as C
from graft_jax.backbone.minirecon import PRESETS as RECON_PRESETS
from graft_jax.backbone.minirecon import MiniReconConfig
from graft_jax.config import BankConfig, GraftConfig, config_from_dict, config_to_dict
from graft_jax.graft import init_graft
from graft_jax.train import CheckpointManager
from graft_jax.train.optimizer import OptimizerConfig
from hosts import GraftOverrides as G
from hosts.pi05 import GEMMA_VARIANTS, GemmaConfig, HostConfig, HostOverrides, ImageEncoderConfig
from hosts.pi05 import PRESETS as HOST_PRESETS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MINI = C.PRESETS["mini"]  # d = 64, 4 heads, 2 blocks, 6 x 8 grid
HOST, BASE = HOST_PRESETS["pi05_mini"], HOST_PRESETS["pi05_mini_base"]  # expert depth 6, grafted (4, 5)
GEMMA = GEMMA_VARIANTS["gemma_300m"]  # width 1024, 8 heads, 1 kv head
IMAGE = BASE.image  # patch 12, width 128, 4 heads
rep = dataclasses.replace

CASES = [
    # BankConfig: sizes, tap list, grid, anchors, bands, depth, depth source
    (lambda: BankConfig(width=0), "width"),
    (lambda: BankConfig(width=-64), "width"),
    (lambda: BankConfig(width=64.0), "width"),  # a size is an int
    (lambda: BankConfig(tap_channels=()), "tap_channels"),
    (lambda: BankConfig(tap_channels=(32, 0)), "tap_channels"),
    (lambda: BankConfig(grid_hw=(0, 8)), "grid_hw"),
    (lambda: BankConfig(grid_hw=(18,)), "grid_hw"),
    (lambda: BankConfig(grid_hw=(100, 24)), "grid_hw"),  # finer than the 72 x 96 image
    (lambda: BankConfig(image_hw=(72, 0)), "image_hw"),
    (lambda: BankConfig(num_views=0), "num_views"),
    (lambda: BankConfig(num_anchors=-1), "num_anchors"),
    (lambda: BankConfig(fourier_bands=-2), "fourier_bands"),
    (lambda: BankConfig(geometry_hidden=0), "geometry_hidden"),
    (lambda: BankConfig(max_depth=0.0), "max_depth"),
    (lambda: BankConfig(max_depth=-1.0), "max_depth"),
    (lambda: BankConfig(max_depth=math.nan), "max_depth"),
    (lambda: BankConfig(depth_source="lidar"), "depth_source"),
    (lambda: BankConfig(coordinates="polar"), "coordinates"),
    (lambda: rep(MINI.bank, coordinates=None), "coordinates"),
    (lambda: BankConfig(tap_pool=0), "tap_pool"),
    (lambda: BankConfig(tap_pool=2.0), "tap_pool"),  # a pooling factor is an int
    (lambda: BankConfig(tap_pool=True), "tap_pool"),
    (lambda: BankConfig(tap_pool=5), "tap_pool"),  # 18 x 24 taps pooled by 5: a 90 x 120 taps' grid > image
    (lambda: BankConfig(grid_hw=(9, 12), tap_pool=9), "tap_pool"),  # 81 rows of taps > 72 image rows
    (lambda: BankConfig(film_init_std=-0.1), "film_init_std"),
    (lambda: BankConfig(embed_scale=math.inf), "embed_scale"),
    (lambda: rep(MINI.bank, width=0), "width"),  # replace re-validates
    # GraftConfig: heads, blocks, host width (bridges only widen), dropout, literals, gains
    (lambda: GraftConfig(num_heads=0), "num_heads"),
    (lambda: GraftConfig(num_heads=3), "num_heads"),  # 1024 % 3
    (lambda: rep(MINI, num_heads=5), "num_heads"),  # 64 % 5
    (lambda: GraftConfig(num_blocks=0), "num_blocks"),
    (lambda: GraftConfig(host_width=512), "host_width"),  # narrower than bank.width 1024, no bridges
    (lambda: GraftConfig(host_width=0), "host_width"),
    (lambda: GraftConfig(p_drop=-0.1), "p_drop"),
    (lambda: GraftConfig(p_drop=1.5), "p_drop"),
    (lambda: GraftConfig(p_drop=1.0), "p_drop"),  # the graft would never run (draw_kappa refuses it too)
    (lambda: GraftConfig(logit_scale="dot"), "logit_scale"),
    (lambda: GraftConfig(mode="loose"), "mode"),
    (lambda: GraftConfig(logit_gain_max=0.0), "logit_gain_max"),
    (lambda: GraftConfig(logit_gain_init=9.0), "logit_gain_init"),  # above the clamp at 8
    (lambda: GraftConfig(out_init_std=-1.0), "out_init_std"),
    (lambda: GraftConfig(bank={"width": 64}), "bank"),
    (lambda: C.preset("mini", p_drop=2.0), "p_drop"),
    # GemmaConfig (width need not be heads x head_dim: Gemma 2B is 2048 with 8 x 256)
    (lambda: rep(GEMMA, width=0), "width"),
    (lambda: rep(GEMMA, depth=-1), "depth"),
    (lambda: rep(GEMMA, head_dim=0), "head_dim"),
    (lambda: rep(GEMMA, mlp_dim=0), "mlp_dim"),
    (lambda: rep(GEMMA, num_heads=0), "num_heads"),
    (lambda: rep(GEMMA, num_kv_heads=3), "num_kv_heads"),  # 8 query heads in 3 K/V groups
    # ImageEncoderConfig
    (lambda: ImageEncoderConfig(patch=0, width=128, depth=2, mlp_dim=256, num_heads=4), "patch"),
    (lambda: rep(IMAGE, depth=0), "depth"),
    (lambda: rep(IMAGE, num_heads=0), "num_heads"),
    (lambda: rep(IMAGE, num_heads=5), "num_heads"),  # 128 % 5
    (lambda: rep(IMAGE, stem_strides=(2, 2, 2)), "stem_strides"),  # 8 != patch 12
    (lambda: rep(IMAGE, stem_strides=(12, 0)), "stem_strides"),
    (lambda: rep(IMAGE, width=4, num_heads=1, stem_strides=(1, 1, 1, 2, 2, 3)), "stem_strides"),  # 4 / 2**5
    # HostConfig: grafted blocks, sizes, the graft against the host
    (lambda: BASE.replace(grafted=(4, 6)), "grafted"),  # block 6 of a 6-block expert
    (lambda: BASE.replace(grafted=(-1, 5)), "grafted"),
    (lambda: BASE.replace(grafted=(3, 3)), "grafted"),  # duplicated
    (lambda: BASE.replace(grafted=(5, 4)), "grafted"),  # not increasing
    (lambda: BASE.replace(grafted=()), "grafted"),
    (lambda: BASE.replace(grafted="first_third"), "grafted"),
    (lambda: HOST.replace(grafted=(3, 4, 5)), "graft.num_blocks"),  # the graft has 2 blocks
    (lambda: HOST.replace(graft=rep(HOST.graft, host_width=256)), "graft.host_width"),  # expert is 128
    (lambda: BASE.replace(num_views=2, graft=HOST.graft), "graft.num_views"),
    (lambda: BASE.replace(expert=rep(BASE.expert, depth=4)), "expert.depth"),
    (lambda: BASE.replace(trunk="gemma_2b"), "trunk"),
    (lambda: BASE.replace(image_hw=(70, 96)), "image_hw"),  # patch 12
    (lambda: BASE.replace(horizon=0), "horizon"),
    (lambda: BASE.replace(action_dim=0), "action_dim"),
    (lambda: BASE.replace(num_views=0), "num_views"),
    (lambda: BASE.replace(num_steps=0), "num_steps"),
    (lambda: BASE.replace(lora_rank=-1), "lora_rank"),
    # OptimizerConfig: learning rates and steps
    (lambda: OptimizerConfig(peak_lr=0.0), "peak_lr"),
    (lambda: OptimizerConfig(peak_lr=-1e-3), "peak_lr"),
    (lambda: OptimizerConfig(decay_lr=-1e-6), "decay_lr"),
    (lambda: OptimizerConfig(warmup_steps=-1), "warmup_steps"),
    (lambda: OptimizerConfig(decay_steps=0), "decay_steps"),
    (lambda: OptimizerConfig(warmup_steps=10, decay_steps=10), "decay_steps"),
    (lambda: OptimizerConfig(b1=1.0), "b1"),
    (lambda: OptimizerConfig(eps=-1.0), "eps"),
    (lambda: OptimizerConfig(clip_gradient_norm=0.0), "clip_gradient_norm"),
    # TrainConfig (benchmarks.run.train)
    (lambda: T.TrainConfig(steps=0), "steps"),
    (lambda: T.TrainConfig(batch_size=0), "batch_size"),
    (lambda: T.TrainConfig(batch_size=32, microbatches=3), "microbatches"),
    (lambda: T.TrainConfig(graft=G(warmup_steps=-1)), "warmup_steps"),
    (lambda: T.TrainConfig(steps=400, graft=G(warmup_steps=400)), "graft.warmup_steps"),  # no full stage left
    (lambda: rep(T.get_preset("pi05_mini_graft"), steps=50), "graft.warmup_steps"),  # its warmup is 60
    (lambda: T.TrainConfig(log_interval=0), "log_interval"),
    (lambda: T.TrainConfig(save_interval=0), "save_interval"),
    (lambda: T.TrainConfig(keep=0), "keep"),
    (lambda: T.TrainConfig(fsdp_devices=0), "fsdp_devices"),
    (lambda: T.TrainConfig(finetune="lora", lora_rank=0), "lora_rank"),
    (lambda: T.TrainConfig(graft=G(p_drop=1.0)), "p_drop"),
    (lambda: T.TrainConfig(graft=G(lr_scale=0.0)), "lr_scale"),
    (lambda: T.TrainConfig(graft=G(out_init_std=-0.01)), "out_init_std"),
    (lambda: T.TrainConfig(stop_after_s=-1.0), "stop_after_s"),
    (lambda: T.TrainConfig(finetune="partial"), "finetune"),
    (lambda: T.TrainConfig(graft=G(logit_scale="dot")), "logit_scale"),
    (lambda: T.TrainConfig(graft=G(logit_gain_init=0.0)), "logit_gain_init"),
    (lambda: T.TrainConfig(host="pi05_mini", graft=G(logit_gain_init=9.0)), "logit_gain_init"),  # > clamp
    (lambda: T.TrainConfig(graft=G(center="values")), "center"),
    (lambda: T.TrainConfig(graft=G(attention_loss=-1.0)), "attention_loss"),
    (lambda: T.TrainConfig(graft={"p_drop": 0.0}), "graft"),
    (lambda: T.TrainConfig(dtype="float16"), "dtype"),
    (lambda: T.TrainConfig(graft=G(coordinates="polar")), "coordinates"),
    (lambda: T.TrainConfig(graft=G(fourier_bands=-1)), "fourier_bands"),
    (lambda: T.TrainConfig(graft=G(fourier_bands=2.5)), "fourier_bands"),
    (lambda: T.TrainConfig(graft=G(depth_source="lidar")), "depth_source"),
    (lambda: T.TrainConfig(graft=G(tap_pool=0)), "tap_pool"),
    (lambda: T.TrainConfig(host="pi05_mini", graft=G(tap_pool=5)), "tap_pool"),  # 5 divides neither 18, 24
    (lambda: T.TrainConfig(optimizer=OptimizerConfig(peak_lr=0.0)), "peak_lr"),
    (lambda: T.TrainConfig(host="pi05_mini_bass"), "host"),  # one registry: hosts.pi05.PRESETS
    (lambda: T.TrainConfig(host_overrides={"horizon": 8}), "host_overrides"),
    # HostOverrides (hosts.pi05): its own sizes, then the host's checks on what it sets
    (lambda: HostOverrides(horizon=0), "horizon"),
    (lambda: HostOverrides(num_steps=2.5), "num_steps"),
    (lambda: HostOverrides(stem_strides=(5,)).apply(BASE), "stem_strides"),  # product != patch 12
    (lambda: HostOverrides(grafted=(6,)).apply(HOST), "grafted"),  # a 6-block expert
    (lambda: T.TrainConfig(host_overrides=HostOverrides(stem_strides=(2, 2))), "stem_strides"),  # at once
    # DataConfig
    (lambda: T.DataConfig(frame_stride=0), "frame_stride"),
    (lambda: T.DataConfig(max_frames=0), "max_frames"),
    (lambda: T.DataConfig(tasks=()), "tasks"),
    (lambda: T.DataConfig(tasks=("",)), "tasks"),
    (lambda: T.DataConfig(configs=()), "configs"),
    (lambda: T.DataConfig(root=""), "root"),
    (lambda: T.DataConfig(delta_actions="yes"), "delta_actions"),
    # MiniReconConfig (the in-project backbone)
    (lambda: MiniReconConfig(arch="mlp"), "arch"),
    (lambda: MiniReconConfig(patch=0), "patch"),
    (lambda: MiniReconConfig(patch=5), "image_hw"),  # 72 x 96 is not a multiple of 5
    (lambda: MiniReconConfig(width=0), "width"),
    (lambda: MiniReconConfig(num_heads=5), "num_heads"),  # 96 % 5
    (lambda: MiniReconConfig(tap_layers=()), "tap_layers"),
    (lambda: MiniReconConfig(tap_layers=(2, 2, 3)), "tap_layers"),
    (lambda: MiniReconConfig(tap_layers=(0, 6)), "tap_layers"),  # 6 blocks: ids 0..5
    (lambda: MiniReconConfig(arch="conv", conv_channels=()), "conv_channels"),
    (lambda: MiniReconConfig(min_depth=0.0), "min_depth"),
    (lambda: MiniReconConfig(max_depth=0.01), "max_depth"),
    (lambda: MiniReconConfig(init_depth=20.0), "init_depth"),
]


@pytest.mark.parametrize(("make", "field"), CASES, ids=[f"{i}-{f}" for i, (_, f) in enumerate(CASES)])
def test_bad_config_raises_value_error_naming_the_field(make, field):
    with pytest.raises(ValueError, match=rf"^{re.escape(field)}: expected .+, got "):
        make()


def test_message_names_field_value_and_what_is_allowed():
    with pytest.raises(ValueError) as err:
        GraftConfig(num_heads=0)
    assert str(err.value) == "num_heads: expected a positive divisor of width 1024, got 0"
    with pytest.raises(ValueError) as err:
        BankConfig(depth_source="lidar")
    assert str(err.value) == "depth_source: expected one of ['measured', 'predicted'], got 'lidar'"


PRESETS = [
    *((f"graft:{k}", GraftConfig, v) for k, v in C.PRESETS.items()),
    *((f"host:{k}", HostConfig, v) for k, v in HOST_PRESETS.items()),
    *((f"train:{k}", T.TrainConfig, v) for k, (_, v) in T.PRESETS.items()),
    ("train:graft", T.TrainConfig, T.TrainConfig(graft=G(tap_pool=2, center="keys", fourier_bands=0))),
    ("train:host_overrides", T.TrainConfig,
     T.TrainConfig(host_overrides=HostOverrides(horizon=8, num_steps=4, grafted=(3, 4, 5),
                                                stem_strides=(6, 2)))),
    *((f"gemma:{k}", GemmaConfig, v) for k, v in GEMMA_VARIANTS.items()),
    *((f"backbone:{k}", MiniReconConfig, v) for k, v in RECON_PRESETS.items()),
    *((f"train_backbone:{k}", MiniReconConfig, v.model) for k, v in TB.PRESETS.items()),
    ("data:suite", T.DataConfig, T.SUITE_DATA),
]


@pytest.mark.parametrize(("cls", "cfg"), [p[1:] for p in PRESETS], ids=[p[0] for p in PRESETS])
def test_every_preset_constructs_and_round_trips(cls, cfg):
    assert type(cfg) is cls
    assert dataclasses.replace(cfg) == cfg  # __post_init__ re-run on the preset's own values
    back = config_from_dict(cls, config_to_dict(cfg))
    assert back == cfg and hash(back) == hash(cfg)  # tuples come back as tuples (pi05_full's grafted too)


def test_only_added_fields_may_be_absent_from_an_older_config():
    """A host config written before ImageEncoderConfig.stem_strides existed loads as linear patchify;
    any other missing field is still refused by name."""
    old = config_to_dict(BASE)
    del old["image"]["stem_strides"]
    assert config_from_dict(HostConfig, old).image.stem_strides == ()
    del old["image"]["depth"]
    with pytest.raises(ValueError, match=r"missing config fields \['depth'\]"):
        config_from_dict(HostConfig, old)


def test_host_overrides_replace_fields_and_the_graft_follows():
    """--host-overrides: the set fields replace the preset's; the graft is re-derived for the new blocks
    and keeps every other field; unset overrides give the preset itself."""
    assert HostOverrides().apply(HOST) is HOST
    cfg = T.TrainConfig(host="pi05_mini", host_overrides=HostOverrides(grafted=(3, 4, 5), horizon=8))
    host = cfg.host_config()
    assert host.grafted_blocks == (3, 4, 5) and host.graft.num_blocks == 3 and host.horizon == 8
    assert rep(host.graft, num_blocks=2) == T.TrainConfig(host="pi05_mini").host_config().graft  # only that
    conv = T.TrainConfig(host="pi05_mini_base", host_overrides=HostOverrides(stem_strides=(2, 2, 3)))
    assert conv.host_config() == HOST_PRESETS["pi05_mini_conv_base"]


def test_graft_logit_gain_init_reaches_the_graft_and_nothing_else():
    """--graft.logit-gain-init (an ablation arm): the resolved graft starts every head's gain there, and the
    graft config differs from the preset's in that field only; the default is the paper's 3."""
    g = T.TrainConfig(host="pi05_tiny", graft=G(logit_gain_init=8.0)).host_config().graft
    assert g.logit_gain_init == 8.0 and g.logit_gain_max == 8.0
    assert rep(g, logit_gain_init=3.0) == T.TrainConfig(host="pi05_tiny").host_config().graft
    gains = [b.primary.logit_gain[...] for b in init_graft(g).blocks]
    assert all(float(x.min()) == float(x.max()) == 8.0 for x in gains)


def test_bank_switches_reach_the_bank_and_nothing_else():
    """--graft.coordinates, --graft.fourier-bands, --graft.depth-source (the geometry and depth ablation
    arms): each sets its BankConfig field and the resolved graft differs from the default run's in that field
    only; the defaults are the paper's bank (world + hand coordinates, B = 10, measured depth)."""
    default = T.TrainConfig(host="pi05_tiny").host_config().graft
    assert (default.bank.coordinates, default.bank.fourier_bands, default.bank.depth_source) == (
        "world_hand", 10, "measured")
    for field, value in (("coordinates", "camera"), ("fourier_bands", 0), ("depth_source", "predicted")):
        g = T.TrainConfig(host="pi05_tiny", graft=G(**{field: value})).host_config().graft
        assert getattr(g.bank, field) == value
        assert rep(g, bank=rep(g.bank, **{field: getattr(default.bank, field)})) == default


def test_configs_written_before_the_bank_switches_load_as_the_paper_bank():
    """A stored host config without BankConfig.coordinates (checkpoints before it) loads as "world_hand";
    a TrainConfig of the flat layout without the bank_* fields loads as the run it was."""
    old = config_to_dict(HOST)
    del old["graft"]["bank"]["coordinates"]
    assert config_from_dict(HostConfig, old) == HOST and HOST.graft.bank.coordinates == "world_hand"
    run = T.get_preset("pi05_mini_graft")
    old = {k: v for k, v in flat_config(run).items() if not k.startswith("bank_")}
    assert len(old) == len(flat_config(run)) - 3 and config_from_dict(T.TrainConfig, old) == run


def test_tap_pool_pools_the_same_taps_onto_a_coarser_bank_and_old_configs_read_it_as_one():
    """--graft.tap-pool k (the pooled_bank arm): the bank's grid is the taps' grid / k, the taps' grid stays
    the backbone's (18 x 24) and nothing else of the graft changes; a stored config without tap_pool
    (written before it) reads back with 1, the unpooled bank it ran."""
    default = T.TrainConfig(host="pi05_tiny").host_config().graft
    assert (default.bank.tap_pool, default.bank.grid_hw, default.bank.tap_tokens) == (1, (18, 24), 432)
    g = T.TrainConfig(host="pi05_tiny", graft=G(tap_pool=2)).host_config().graft
    assert (g.bank.tap_pool, g.bank.grid_hw, g.bank.tap_grid_hw) == (2, (9, 12), (18, 24))
    assert (g.bank.num_tokens, g.bank.tap_tokens) == (108, 432)
    assert rep(g, bank=rep(g.bank, grid_hw=(18, 24), tap_pool=1)) == default
    three = T.TrainConfig(host="pi05_tiny", graft=G(tap_pool=3)).host_config().graft.bank
    assert (three.grid_hw, three.tap_grid_hw) == ((6, 8), (18, 24))
    old = config_to_dict(g.bank)
    del old["tap_pool"]
    assert config_from_dict(BankConfig, old) == rep(g.bank, tap_pool=1)
    host = config_to_dict(HOST)
    del host["graft"]["bank"]["tap_pool"]
    assert config_from_dict(HostConfig, host) == HOST and HOST.graft.bank.tap_pool == 1
    run = config_to_dict(T.get_preset("pi05_mini_graft"))
    del run["graft"]["tap_pool"]
    assert config_from_dict(T.TrainConfig, run).graft.tap_pool == 1


def test_geometric_bias_switch_reaches_the_graft_and_old_configs_read_it_as_off():
    """--graft.geometric-bias: the resolved graft has it (and only it changed), with its sigma's init 0.1 m;
    a stored TrainConfig, host config or GraftConfig without it (written before it) reads back as off;
    a non-bool is a ValueError naming the field."""
    default = T.TrainConfig(host="pi05_tiny").host_config().graft
    g = T.TrainConfig(host="pi05_tiny", graft=G(geometric_bias=True)).host_config().graft
    assert g == rep(default, geometric_bias=True) and not default.geometric_bias
    assert g.geometric_sigma_init == 0.1
    run = config_to_dict(T.get_preset("pi05_mini_graft"))
    for name in ("geometric_bias", "geometric_sigma_init"):
        del run["graft"][name]
    assert config_from_dict(T.TrainConfig, run).graft == T.get_preset("pi05_mini_graft").graft
    host = config_to_dict(HOST)
    for name in ("geometric_bias", "geometric_sigma_init"):
        del host["graft"][name]
    assert config_from_dict(HostConfig, host) == HOST and not HOST.graft.geometric_bias
    with pytest.raises(ValueError, match="^geometric_bias"):
        G(geometric_bias="yes")
    wide = T.TrainConfig(host="pi05_tiny", graft=G(geometric_bias=True, geometric_sigma_init=0.5))
    assert wide.host_config().graft == rep(g, geometric_sigma_init=0.5)
    with pytest.raises(ValueError, match="^geometric_sigma_init"):
        T.TrainConfig(host="pi05_tiny", graft=G(geometric_bias=True, geometric_sigma_init=-0.1)).host_config()


def test_shipped_base_config_resolves_to_its_stored_host():
    """The shipped base stores its host by name (and no host_overrides, delta_actions: written before
    them): its TrainConfig loads, and resolving it gives the host config its checkpoint holds."""
    meta = CheckpointManager(os.path.join(ROOT, "benchmarks/assets/pi05_mini_base/checkpoints")).read_meta()
    assert meta["config"]["host"] == "pi05_mini_base" and "host_overrides" not in meta["config"]
    cfg = config_from_dict(T.TrainConfig, meta["config"])
    assert cfg.host_config() == config_from_dict(HostConfig, meta["host_config"])  # (stem_strides: added)


# The flat TrainConfig layout of checkpoints written before GraftOverrides (the shipped bases, the committed
# ablation evaluations' recipes): each graft switch a top-level field of its own name.
FLAT_NAMES = {"p_drop": "p_drop", "out_init_std": "graft_out_init_std", "logit_scale": "graft_logit_scale",
              "logit_gain_init": "graft_logit_gain_init", "logit_gain_max": "graft_logit_gain_max",
              "logit_gain_param": "graft_logit_gain_param", "center": "graft_center",
              "attention_loss": "graft_attention_loss", "tap_pool": "graft_tap_pool",
              "coordinates": "bank_coordinates", "fourier_bands": "bank_fourier_bands",
              "depth_source": "bank_depth_source", "warmup_steps": "graft_warmup_steps",
              "lr_scale": "graft_lr_scale"}
# Switches added after the nested layout have no flat name: a flat config predates them and ran their default.
NESTED_ONLY = ("geometric_bias", "geometric_sigma_init")


def flat_config(cfg) -> dict:
    """config_to_dict(cfg) in the flat layout (written out by hand, not through MOVED_FIELDS)."""
    d = config_to_dict(cfg)
    graft = d.pop("graft")
    assert not any(graft[k] != getattr(G(), k) for k in NESTED_ONLY)  # a flat config cannot hold them
    return {**d, **{FLAT_NAMES[k]: v for k, v in graft.items() if k not in NESTED_ONLY}}


def test_a_flat_config_of_the_old_layout_reads_into_the_nested_graft():
    """A stored TrainConfig of the flat layout (graft_tap_pool, bank_coordinates, p_drop, ... at the top)
    reads back as the nested TrainConfig.graft with the same values, so old checkpoints load, resume and
    keep their evaluations (whose keys compare recipes read back through config_from_dict)."""
    run = rep(T.get_preset("pi05_mini_graft"), graft=G(tap_pool=2, lr_scale=10.0, center="keys", p_drop=0.0,
                                                      coordinates="camera", warmup_steps=7))
    flat = flat_config(run)
    assert "graft" not in flat and flat["graft_tap_pool"] == 2 and flat["bank_coordinates"] == "camera"
    assert config_from_dict(T.TrainConfig, flat) == run
    assert config_to_dict(config_from_dict(T.TrainConfig, flat)) == config_to_dict(run)
    # every switch of the flat layout's time has its old name
    assert set(FLAT_NAMES) | set(NESTED_ONLY) == {f.name for f in dataclasses.fields(G)}
    assert set(T.TrainConfig.MOVED_FIELDS) == set(FLAT_NAMES.values())
    with pytest.raises(ValueError, match="graft_tap_pool: given both"):
        config_from_dict(T.TrainConfig, {**config_to_dict(run), "graft_tap_pool": 2})
    with pytest.raises(ValueError, match=r"unknown config fields \['graft_tap_pools'\]"):
        config_from_dict(T.TrainConfig, {**flat, "graft_tap_pools": 2})


def test_the_default_graft_overrides_are_every_presets_graft():
    """GraftOverrides() applied to any host preset's graft changes nothing, so a run with the defaults is
    the preset (and `policy.host_config(name)`, which applies none, agrees with TrainConfig's)."""
    for name, cfg in hosts.PRESETS.items():
        if cfg.graft is not None:
            assert G().apply(cfg.graft) == cfg.graft, name
    g = G(tap_pool=2, center="keys", p_drop=0.0).apply(HOST.graft)
    assert (g.bank.grid_hw, g.bank.center_sample, g.center_keys, g.p_drop) == ((9, 12), False, True, 0.0)


def test_committed_ablation_recipes_read_as_todays_arms():
    """The recipes kept in committed evaluations (benchmarks/results/ablate_validation/eval_*.json, written
    in the flat layout) read back equal to today's arm configs: the kept evaluations stay valid."""
    import json

    import benchmarks.run.ablate as A
    from benchmarks.run.experiment import _kept_key

    a = A.PRESETS["validation"][1]
    x = a.experiment
    x = rep(x, data=rep(x.data, max_frames=x.steps * x.batch_size))  # run_sweep's rule
    a = rep(a, experiment=x)
    folder = os.path.join(ROOT, "benchmarks/results/ablate_validation")
    checked = 0
    for name in ("graft", "pooled_bank", "selection_seed1", "log_gain", "center_keys", "fair_base_seed1"):
        path = os.path.join(folder, f"eval_{name}.json")
        if not os.path.exists(path):
            continue
        with open(path) as fh:
            saved = json.load(fh)
        assert "graft" not in saved["eval"]["recipe"]  # the flat layout
        want = json.loads(json.dumps(config_to_dict(A.arm_config(a, name, os.path.join("runs", a.run)))))
        assert _kept_key(saved)["recipe"] == want, name
        checked += 1
    assert checked == 6
