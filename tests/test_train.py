"""benchmarks.run.train on the tiny test host: a few steps, checkpoint, resume, strict loading, 2 devices.

The synthetic frames are random but well-formed (pinhole K, rigid T, depth in mm), so every number
checked here is about the trainer (resumed losses equal uninterrupted ones bitwise; two forced host
devices reproduce the one-device losses), not about the task.
"""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from benchmarks.run import train as T
from graft_jax.train import CheckpointManager
from hosts import GraftOverrides

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def synth_frames(n: int = 8, horizon: int = 8, seed: int = 0) -> dict:
    r = np.random.default_rng(seed)
    K = np.array([[80, 0, 47.5], [0, 80, 35.5], [0, 0, 1]], np.float32)
    Tm = np.tile(np.eye(4, dtype=np.float32), (3, 1, 1))
    Tm[:, 2, 3] = 0.9
    Tm[1, 1, 3], Tm[2, 1, 3] = 0.2, -0.2
    return {
        "rgb": r.integers(0, 255, (n, 3, 72, 96, 3), dtype=np.uint8),
        "depth_mm": r.integers(500, 900, (n, 3, 72, 96)).astype(np.uint16),
        "K": np.tile(K, (n, 3, 1, 1)),
        "T_cam_to_world": np.tile(Tm, (n, 1, 1, 1)),
        "state": r.normal(size=(n, 8)).astype(np.float32),
        "actions": r.normal(size=(n, horizon, 8)).astype(np.float32),
        "instruction": ["touch the centre of the top of the box with the left gripper"] * n,
    }


def use_compile_cache(tmp_path_factory) -> None:
    """One XLA cache per pytest session: runs with the same HLO (base, resumed, fair base) compile once."""
    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.getbasetemp() / "xla_cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def tiny(tmp, name, **kw) -> T.TrainConfig:
    base = dict(
        host="pi05_tiny_base",
        exp_name=name,
        runs_dir=str(tmp),
        steps=4,
        batch_size=4,
        log_interval=1,
        save_interval=2,
        backbone=None,
        progress=False,
    )
    return T.TrainConfig(**{**base, **kw})


def tiny_backbone(tmp) -> str:
    """A saved MiniRecon at random init with the tiny graft's taps (2 x 16 on the 18 x 24 grid) and depth."""
    from flax import nnx

    from graft_jax.backbone import MiniRecon, MiniReconConfig, save_backbone

    cfg = MiniReconConfig(width=16, num_blocks=2, num_heads=2, tap_layers=(0, 1), head_width=16)
    return str(save_backbone(tmp / "backbone", MiniRecon(cfg, rngs=nnx.Rngs(0))))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("runs")
    use_compile_cache(tmp_path_factory)
    frames = synth_frames()
    full = T.train(tiny(tmp, "full"), frames)
    first = T.train(tiny(tmp, "resumed", steps=2), frames)
    resumed = T.train(tiny(tmp, "resumed", steps=4, resume=True), frames)
    return tmp, frames, full, first, resumed


def test_resume_continues_with_the_same_losses(runs):
    tmp, _, full, first, resumed = runs
    assert sorted(full["losses"]) == [1, 2, 3, 4] and full["step"] == 4
    assert first["losses"][2] == full["losses"][2]
    # Steps 3 and 4 after a restart from the step-2 checkpoint: params, optimizer state, RNG and the
    # data position were restored, so the losses are bitwise those of the uninterrupted run.
    assert resumed["losses"][3] == full["losses"][3]
    assert resumed["losses"][4] == full["losses"][4]
    log = [json.loads(x) for x in open(tmp / "resumed" / "metrics.jsonl")]
    assert [r["step"] for r in log] == [1, 2, 3, 4] and all(np.isfinite(r["loss"]) for r in log)
    meta = CheckpointManager(tmp / "resumed" / "checkpoints").read_meta()
    assert meta["data_position"] == 4 and len(meta["frame"]["centre"]) == 3
    assert len(meta["norm_stats"]["actions"]["q01"]) == 8 and meta["config"]["host"] == "pi05_tiny_base"


def test_stop_after_s_saves_and_resume_finishes_bitwise(runs):
    tmp, frames, full, *_ = runs
    stopped = T.train(tiny(tmp, "timed", stop_after_s=0.0), frames)  # out of time after the first step
    assert stopped["step"] == 1 and not stopped["finished"]
    assert CheckpointManager(tmp / "timed" / "checkpoints").latest_step() == 1
    done = T.train(tiny(tmp, "timed", resume=True), frames)
    assert done["finished"]
    assert [done["losses"][k] for k in (2, 3, 4)] == [full["losses"][k] for k in (2, 3, 4)]


def test_existing_run_needs_resume_or_overwrite(runs):
    tmp, frames, *_ = runs
    with pytest.raises(ValueError, match="--resume or --overwrite"):
        T.train(tiny(tmp, "full"), frames)


def test_resume_refusal_of_a_truncated_checkpoint_is_the_last_line(runs, tmp_path):
    """train(resume=True), as `python -m benchmarks.run.train ... --resume` runs it, in a fresh process on a
    copy of the 4-step run with every array file emptied: the restore's refusal (the checkpoint, step 4, the
    entry) is the last line of stderr, the run's checkpoint manager closed before it is raised. Every file:
    with the largest spared, a full run of the suite once found all of step 4's arrays in it (OCDBT packs
    arrays into files as its writers finish) and resumed (2026-12-25)."""
    import shutil

    from tests.test_invariant import refused_last, truncate_array_files

    tmp, *_ = runs
    shutil.copytree(tmp / "full", tmp_path / "full")
    truncate_array_files(tmp_path / "full", spare_largest=False)
    code = ("from benchmarks.run import train as T; from tests.test_train import synth_frames, tiny; "
            f"T.train(tiny({str(tmp_path)!r}, 'full', steps=6, resume=True), synth_frames())")
    refused_last(["-c", code], str(tmp_path / "full"), 4)


def test_strict_load_names_missing_graft_params(runs):
    """A base checkpoint restored as a grafted host: every graft parameter is named missing."""
    from benchmarks import policy

    tmp, *_ = runs
    _, abstract = policy.abstract_params(policy.host_config("pi05_tiny"))
    ckpt = CheckpointManager(tmp / "full" / "checkpoints")
    with pytest.raises(ValueError, match=r"missing parameters \(\d+\): graft/"):
        ckpt.restore_groups(["graft", "host"], abstract)
    with pytest.raises(ValueError, match="frame params missing"):
        policy.frame_from_meta({"frame": None}, "checkpoint x")


def test_delta_actions_are_relative_to_the_state_and_inherited_from_the_base(runs):
    from benchmarks import policy

    tmp, frames, *_ = runs
    a, s = frames["actions"], frames["state"]
    rel = policy.delta_actions(a, s)
    np.testing.assert_array_equal(rel[..., [3, 7]], a[..., [3, 7]])  # grippers stay absolute
    np.testing.assert_allclose(rel[..., 0:3], a[..., 0:3] - s[:, None, 0:3], atol=1e-6)
    np.testing.assert_allclose(rel[..., 4:7], a[..., 4:7] - s[:, None, 4:7], atol=1e-6)
    np.testing.assert_allclose(policy.absolute_actions(rel, s), a, atol=1e-6)
    # The default run (absolute targets) fits its action normalisation on the world-frame chunks.
    pct = lambda x: np.percentile(x.reshape(-1, 8).astype(np.float64), 1, axis=0)  # noqa: E731  float64 q01
    meta = CheckpointManager(tmp / "full" / "checkpoints").read_meta()
    np.testing.assert_allclose(meta["norm_stats"]["actions"]["q01"], pct(a), rtol=1e-5, atol=1e-6)
    assert not policy.load_policy(str(tmp / "full")).delta_actions
    # A delta run fits it on the relative chunks, and a run from it keeps that action space.
    T.train(tiny(tmp, "delta", steps=1, data=T.DataConfig(delta_actions=True)), frames)
    delta_meta = CheckpointManager(tmp / "delta" / "checkpoints").read_meta()
    np.testing.assert_allclose(delta_meta["norm_stats"]["actions"]["q01"], pct(rel), rtol=1e-5, atol=1e-6)
    cont = T.train(tiny(tmp, "from_delta", steps=1, init_from=str(tmp / "delta")), frames)
    cont_meta = CheckpointManager(tmp / "from_delta" / "checkpoints").read_meta()
    assert cont["step"] == 1 and cont_meta["config"]["data"]["delta_actions"] is True
    assert policy.load_policy(str(tmp / "from_delta")).delta_actions


@pytest.mark.slow
def test_augment_images_is_a_data_switch_recorded_with_the_run(runs):
    tmp, frames, full, *_ = runs
    aug = T.train(tiny(tmp, "augmented", steps=2, data=T.DataConfig(augment_images=True)), frames)
    # The same init, batches and flow draws as "full": only the images differ, so the first update does
    # and the second step's loss with it (the tiny host's loss at init does not read the images).
    assert np.isfinite(aug["losses"][2]) and aug["losses"][2] != full["losses"][2]
    meta = CheckpointManager(tmp / "augmented" / "checkpoints").read_meta()
    assert meta["config"]["data"]["augment_images"] is True
    with pytest.raises(ValueError, match="augment_images"):
        T.DataConfig(augment_images="yes")


@pytest.mark.slow
def test_bank_switches_train_and_are_stored_with_the_run(runs):
    """graft coordinates "camera" and depth_source "predicted" (two ablation arms' switches, one run:
    one compile) train from the base; the stored configs hold both, evaluate reads the run back, and its
    banks are built from the backbone's depth, precomputed per frame: the measured depth is not read."""
    from flax import nnx

    from benchmarks import policy

    tmp, frames, *_ = runs
    cfg = tiny(tmp, "camera_predicted", host="pi05_tiny", steps=1, init_from=str(tmp / "full"),
               backbone=tiny_backbone(tmp),
               graft=GraftOverrides(coordinates="camera", depth_source="predicted"))
    out = T.train(cfg, frames)
    assert out["finished"] and np.isfinite(out["losses"][1]) and out["invariant"]["passed"]
    meta = CheckpointManager(tmp / "camera_predicted" / "checkpoints").read_meta()
    bank = meta["host_config"]["graft"]["bank"]
    assert (bank["coordinates"], bank["depth_source"], bank["fourier_bands"]) == ("camera", "predicted", 10)
    run = meta["config"]
    assert (run["graft"]["coordinates"], run["graft"]["depth_source"]) == ("camera", "predicted")
    # its centre and scale are fitted on camera-frame points; the hand frames stay the base's
    base_frame = CheckpointManager(tmp / "full" / "checkpoints").read_meta()["frame"]
    cam = policy.fit_frame_from(frames, cfg.host_config().graft.bank.grid_hw, camera_frame=True)
    np.testing.assert_allclose(meta["frame"]["centre"], np.asarray(cam.centre), rtol=1e-6)
    np.testing.assert_allclose(meta["frame"]["scale"], float(cam.scale), rtol=1e-6)
    assert meta["frame"]["hand_centres"] == base_frame["hand_centres"]
    assert not np.allclose(meta["frame"]["centre"], base_frame["centre"], atol=1e-3)
    pol = policy.load_policy(str(tmp / "camera_predicted"))  # the backbone from the run's metadata
    assert pol.host_cfg == cfg.host_config()
    raw = {k: v[:2] for k, v in frames.items()}
    taps, depth = pol.frozen(raw["rgb"])
    images = raw["rgb"].astype(np.float32) / 127.5 - 1.0
    want = nnx.jit(lambda bb, x: bb.depth(x))(pol.backbone, images)  # jitted: eager compiles op by op
    np.testing.assert_allclose(depth, np.asarray(want), rtol=1e-5)  # metres, on the grid
    obs, _ = policy.to_batch(raw, pol.host_cfg, pol.norm, taps, depth)
    banks = pol.banks(obs, "graft")
    halved, _ = policy.to_batch({**raw, "depth_mm": raw["depth_mm"] // 2}, pol.host_cfg, pol.norm, taps,
                                depth)
    assert np.all(np.isfinite(banks)) and np.array_equal(pol.banks(halved, "graft"), banks)
    farther = obs.replace(predicted_depth=obs.predicted_depth * 1.5)
    assert not np.array_equal(pol.banks(farther, "graft"), banks)
    # given taps and no backbone to predict depth with: refused before anything compiles
    with pytest.raises(ValueError, match="^backbone: "):
        T.train(dataclasses.replace(cfg, exp_name="no_backbone", backbone=None), frames, taps=taps)


def test_graft_needs_the_base(runs):
    tmp, frames, *_ = runs
    with pytest.raises(ValueError, match="init_from"):
        T.train(tiny(tmp, "g", host="pi05_tiny"), frames, taps=(np.zeros((8, 3, 432, 16), np.float16),) * 2)
    # a predicted depth for a graft that reads the measured one (or without the taps it was computed with)
    with pytest.raises(ValueError, match="^predicted_depth: "):
        T.train(tiny(tmp, "g", host="pi05_tiny"), frames, taps=(np.zeros((8, 3, 432, 16), np.float16),) * 2,
                predicted_depth=np.ones((8, 3, 18, 24), np.float32))


def test_preset_registry_and_cli_overrides():
    assert {"pi05_mini_base", "pi05_mini_graft", "pi05_gpu_base", "pi05_gpu_graft"} <= set(T.PRESETS)
    g = T.get_preset("pi05_mini_graft")
    assert (g.graft.p_drop, g.graft.out_init_std, g.finetune) == (0.1, 1e-2, "full")
    assert g.graft.warmup_steps > 0
    assert T.get_preset("pi05_mini_base_fair").steps == g.steps  # the fair base matches the graft's steps
    # 70 steps: more than the preset's graft-only warmup (TrainConfig refuses a run with no full stage)
    code = (
        "import tyro, benchmarks.run.train as T; c = tyro.extras.overridable_config_cli(T.PRESETS, "
        "args=['pi05_mini_graft', '--exp-name', 'x', '--steps', '70', '--optimizer.peak-lr', '0.5', "
        "'--graft.tap-pool', '2']); "
        "print(c.exp_name, c.steps, c.optimizer.peak_lr, c.graft.warmup_steps, "
        "c.host_config().graft.bank.grid_hw); "
        # the host by name, then typed host fields over it; the graft follows the grafted blocks
        "c = tyro.extras.overridable_config_cli(T.PRESETS, args=['pi05_mini_base', '--host', "
        "'pi05_mini_conv', '--host-overrides.horizon', '12', '--host-overrides.grafted', '3', '4', '5']); "
        "h = c.host_config(); print(c.host, h.horizon, *h.image.stem_strides, h.graft.num_blocks)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
        env=dict(os.environ, PYTHONPATH=ROOT),
    )
    lines = out.stdout.splitlines()
    # the preset's warmup kept beside the flag's pooling
    assert lines[0].split() == ["x", "70", "0.5", str(g.graft.warmup_steps), "(9,", "12)"]
    assert lines[1].split() == ["pi05_mini_conv", "12", "2", "2", "3", "3"]


@pytest.mark.slow
def test_init_params_are_create_hosts_weights():
    """The trainer's fresh host (policy.init_params) is hosts.pi05.create_host's for the same seed, leaf
    for leaf bitwise (one construction, threefry keys); another seed draws every random leaf anew."""
    from flax import nnx

    from benchmarks import policy
    from graft_jax.geometry import FrameParams
    from hosts.pi05 import create_host

    cfg = policy.host_config("pi05_tiny", lora_rank=2)  # every group: graft, lora, host, frame
    frame = FrameParams(centre=np.array([0.1, -0.2, 0.4]), scale=np.array(0.7),
                        hand_centres=np.array([[0.2, 0.1, 0.5], [-0.2, 0.1, 0.5]]),
                        hand_scales=np.array([0.3, 0.4]))

    def leaves(model, *filters):
        return {jax.tree_util.keystr(k): np.asarray(v)
                for k, v in jax.tree_util.tree_leaves_with_path(nnx.state(model, *filters))}

    graphdef, params = policy.init_params(cfg, frame, 3)
    fresh = policy.merge(graphdef, params)
    trained, made = leaves(fresh), leaves(create_host(cfg, seed=3, frame=frame))
    other = leaves(create_host(cfg, seed=4, frame=frame))
    assert sorted(trained) == sorted(made) and set(params) == set(policy.GROUPS)
    assert all(trained[k].dtype == made[k].dtype and np.array_equal(trained[k], made[k]) for k in trained)
    drawn = [k for k, v in leaves(fresh, nnx.Param).items() if np.ptp(v) > 0]
    assert len(drawn) > 20 and any("graft" in k for k in drawn) and any("lora_a" in k for k in drawn)
    assert not any(np.array_equal(trained[k], other[k]) for k in drawn)


TWO = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, {root!r})
    from tests.test_train import synth_frames, tiny
    from benchmarks.run import train as T
    out = T.train(tiny({tmp!r}, "two_dev"), synth_frames())
    import jax
    from graft_jax.train import fsdp_sharding, make_mesh
    sh = fsdp_sharding({{"w": jax.ShapeDtypeStruct((1024, 2048), "float32")}}, make_mesh(fsdp_devices=2), 1.0)
    print(json.dumps({{"n": len(jax.devices()), "losses": out["losses"], "fsdp_spec": str(sh["w"].spec)}}))
""")


@pytest.mark.slow
def test_two_forced_host_devices_match_one_device(runs):
    """Data parallel over 2 CPU devices (batch split over the `data` axis) gives the 1-device losses."""
    tmp, _, full, *_ = runs
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu", PYTHONPATH=ROOT
    )
    res = subprocess.run(
        [sys.executable, "-c", TWO.format(root=ROOT, tmp=str(tmp))],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    two = json.loads(res.stdout.strip().splitlines()[-1])
    assert two["n"] == 2
    assert two["fsdp_spec"] == str(jax.sharding.PartitionSpec(None, "fsdp"))  # largest divisible axis split
    two_l = [two["losses"][str(k)] for k in (1, 2, 3, 4)]
    one_l = [full["losses"][k] for k in (1, 2, 3, 4)]
    # Step 1 sees identical params: only the forward's reduction order differs.
    np.testing.assert_allclose(two_l[0], one_l[0], rtol=1e-6)
    # Later steps follow different all-reduce orders of the gradient, which Adam's per-coordinate
    # normalisation amplifies for near-zero coordinates (measured: <= 3e-5 relative after 3 updates).
    np.testing.assert_allclose(two_l, one_l, rtol=2e-4)


@pytest.mark.slow
def test_dit_host_trains_through_the_same_trainer_and_graft_only_keeps_the_host_frozen(runs):
    """The DiT host by preset name alone (no host branch in benchmarks.run.train): a base, then the paper's
    Fast-WAM recipe (finetune graft_only): the host's weights stay bitwise the base's, the graft's move, the
    strict invariant holds on the checkpoint (graft_jax.invariant's CLI too), and evaluate reads it back."""
    from benchmarks import policy
    from graft_jax import invariant

    tmp, frames, *_ = runs
    T.train(tiny(tmp, "dit_base", host="dit_tiny_base", steps=1), frames)
    taps = tuple(np.random.default_rng(1).normal(size=(8, 3, 432, 16)).astype(np.float16) for _ in range(2))
    out = T.train(tiny(tmp, "dit_graft", host="dit_tiny", steps=2, finetune="graft_only",
                       graft=GraftOverrides(p_drop=0.0), init_from=str(tmp / "dit_base")), frames, taps=taps)
    assert out["invariant"]["passed"] and out["invariant"]["drift"] == 0.0
    base = policy.load_policy(str(tmp / "dit_base"))
    graft = policy.load_policy(str(tmp / "dit_graft"), backbone=object())  # trained on given taps
    assert type(graft.host_cfg).__name__ == "DiTConfig" and graft.host_cfg.graft is not None
    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), base.params["host"], graft.params["host"])
    assert all(jax.tree.leaves(same))  # the host never trained
    _, fresh = policy.init_params(graft.host_cfg, policy.frame_from_meta(graft.meta, "graft"), seed=0)
    moved = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b)).max()),
                         graft.params["graft"], fresh["graft"])
    assert max(jax.tree.leaves(moved)) > 2e-5  # the graft did: Adam moves ~lr a step (2.5e-5, 5e-5 in warmup)
    assert invariant.main(["--checkpoint", str(tmp / "dit_graft")]) == 0


def test_oracle_inputs_are_their_closed_forms_and_need_the_target():
    """benchmarks.policy.oracle_inputs: "token" is the target minus each TCP of the state; "attention" is
    uniform over the 3x3 primary-view cells around the target's pinhole projection (synth_frames' camera:
    f = 80 px, principal point (47.5, 35.5), 0.9 m above the origin looking down +z), over every cell when
    the target is out of view."""
    from benchmarks import policy
    from hosts import HostOverrides

    f = synth_frames(2)
    f["target"] = np.array([[0.0, 0.0, 1.9], [0.0, 0.0, 0.0]], np.float32)  # 1 m ahead; behind the camera
    tok = policy.oracle_inputs(f, T.TrainConfig(host="dit_tiny_base", backbone=None,
                                                host_overrides=HostOverrides(oracle="token")).host_config())
    want = f["target"][:, None].astype(np.float64) - np.stack([f["state"][:, 0:3], f["state"][:, 4:7]], 1)
    np.testing.assert_allclose(tok["oracle_offset"], want, rtol=1e-6)
    cfg = T.TrainConfig(host="dit_tiny", backbone=None, host_overrides=HostOverrides(oracle="attention"))
    w = policy.oracle_inputs(f, cfg.host_config())["oracle_attention"]
    grid = np.zeros((18, 24))
    grid[8:11, 11:14] = 1 / 9  # pixel (48, 36) -> cell (36 * 18 // 72, 48 * 24 // 96) = (9, 12)
    np.testing.assert_allclose(w[0], grid.ravel(), rtol=1e-6)
    np.testing.assert_allclose(w[1], np.full(432, 1 / 432), rtol=1e-6)
    soft = T.TrainConfig(host="dit_tiny", backbone=None,
                         host_overrides=HostOverrides(oracle="attention", oracle_mass=0.1)).host_config()
    ws = policy.oracle_inputs(f, soft)["oracle_attention"]  # 0.1 on the cells, 0.9 spread uniformly
    np.testing.assert_allclose(ws[0], 0.1 * grid.ravel() + 0.9 / 432, rtol=1e-6)
    np.testing.assert_allclose(ws[1], np.full(432, 1 / 432), rtol=1e-6)
    with pytest.raises(ValueError, match="oracle_mass"):
        T.TrainConfig(host="dit_tiny", backbone=None,
                      host_overrides=HostOverrides(oracle="attention", oracle_mass=0.0)).host_config()
    with pytest.raises(ValueError, match="target"):
        policy.oracle_inputs({k: v for k, v in f.items() if k != "target"}, cfg.host_config())
    assert policy.oracle_inputs(f, T.TrainConfig(host="dit_tiny", backbone=None).host_config()) == {}
    # a graft with an attention loss gets the same cells as its loss's target, where frames carry a target
    taught = T.TrainConfig(host="dit_tiny", backbone=None,
                           graft=GraftOverrides(attention_loss=0.01)).host_config()
    assert taught.graft.attention_loss == 0.01 and taught.oracle == "none"
    np.testing.assert_array_equal(policy.oracle_inputs(f, taught)["oracle_attention"], w)
    assert policy.oracle_inputs({k: v for k, v in f.items() if k != "target"}, taught) == {}  # evaluation
    with pytest.raises(ValueError, match="attention_loss"):
        T.TrainConfig(host="dit_tiny", graft=GraftOverrides(attention_loss=-1.0))


def test_taps_reach_the_bank_as_stored_and_give_the_banks_of_float32_taps():
    """benchmarks.policy.to_batch keeps the frozen taps' float16 (NumPy's float16 -> float32 cast was most of
    the grafted trainer's batch assembly); the bank casts them on the device, exactly, so the banks (all that
    the taps reach) are bitwise those of taps cast on the host."""
    from benchmarks import policy
    from benchmarks.perf.scaling import synthetic_frames
    from graft_jax.train.normalize import fit_norm_stats
    from hosts.core.flow import make_banks

    cfg = policy.host_config("dit_tiny")
    f = synthetic_frames(cfg, 4, 0)
    norm = fit_norm_stats(f["state"], f["actions"])
    frame = policy.fit_frame_from(f, cfg.graft.bank.grid_hw)
    graphdef, params = policy.init_params(cfg, frame, 0, np.float32)
    rng = np.random.default_rng(2)
    taps = tuple(rng.standard_normal((4, cfg.num_views, cfg.graft.bank.num_tokens, c)).astype(np.float16)
                 for c in cfg.graft.bank.tap_channels)
    stored, _ = policy.to_batch(f, cfg, norm, taps)
    cast, _ = policy.to_batch(f, cfg, norm, tuple(t.astype(np.float32) for t in taps))
    assert all(t.dtype == np.float16 for t in stored.taps) and all(t.dtype == np.float32 for t in cast.taps)
    banks = jax.jit(lambda p, obs: make_banks(policy.merge(graphdef, p), obs, "graft"))
    np.testing.assert_array_equal(np.asarray(banks(params, stored)), np.asarray(banks(params, cast)))
    other, _ = policy.to_batch(f, cfg, norm, tuple(-t for t in taps))
    assert np.abs(np.asarray(banks(params, other)) - np.asarray(banks(params, stored))).max() > 0.1


@pytest.mark.slow
def test_oracle_token_run_restores_its_base_and_keeps_the_new_projection_fresh(tmp_path):
    """init_from a base without the oracle token: every base weight is restored (a learning rate of 1e-9
    leaves them where the base left them), the token's projection starts at its fresh init."""
    from flax import nnx

    from benchmarks import policy
    from benchmarks.policy import load_policy
    from graft_jax.train import OptimizerConfig
    from hosts import HostOverrides

    f = synth_frames(4)
    f["target"] = np.zeros((4, 3), np.float32)
    base = T.train(tiny(tmp_path, "base", host="dit_tiny_base", steps=1), f)
    opt = OptimizerConfig(peak_lr=1e-9, warmup_steps=0, decay_steps=2, decay_lr=0.0)
    run = T.train(tiny(tmp_path, "tok", host="dit_tiny_base", steps=1, init_from=base["run_dir"],
                       optimizer=opt, host_overrides=HostOverrides(oracle="token")), f)
    b, t = load_policy(base["run_dir"]).params["host"], load_policy(run["run_dir"]).params["host"]
    fresh, kept = nnx.split_state(t, nnx.PathContains("oracle_proj"), ...)
    for x, y in zip(jax.tree.leaves(b), jax.tree.leaves(kept), strict=True):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), atol=1e-6)
    _, init = policy.init_params(load_policy(run["run_dir"]).host_cfg, None, 0)
    want = nnx.split_state(init["host"], nnx.PathContains("oracle_proj"), ...)[0]
    for x, y in zip(jax.tree.leaves(want), jax.tree.leaves(fresh), strict=True):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), atol=1e-6)
    assert jax.tree.leaves(fresh) and float(np.abs(np.asarray(jax.tree.leaves(fresh)[-1])).max()) > 0
