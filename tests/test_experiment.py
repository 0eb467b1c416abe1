"""benchmarks.run.experiment and benchmarks.run.base_asset at smoke size, on the tiny host and synthetic
demos.

The demonstrations are well-formed synthetic shards (benchmarks.data.collect's writer), the base a 2-step
tiny run; what is checked is the plumbing: the exported base (bf16 host, exact frame params) is what
both arms start from, finished stages are kept, evaluation seeds come from the command line, and
the report's claims and pooled SEs equal closed forms of the per-task counts.
"""

import dataclasses
import json
import math
import os
import shutil
import threading

import numpy as np
import pytest

from benchmarks import policy
from benchmarks.analysis import report
from benchmarks.data import collect
from benchmarks.data import shards as S
from benchmarks.run import base_asset, demo
from benchmarks.run import experiment as X
from benchmarks.run import train as T
from graft_jax.train import CheckpointManager, fingerprint
from hosts import GraftOverrides
from tests.test_train import synth_frames, tiny, use_compile_cache


def write_demos(root: str, task: str, config: str, n_frames: int = 8) -> None:
    f = synth_frames(n_frames, horizon=1)
    rec = {k: f[k][None] for k in ("rgb", "depth_mm", "K", "T_cam_to_world", "state")}
    rec |= {"anchors": f["T_cam_to_world"][None, :, 1:, :3, 3], "action": f["actions"][None, :, 0],
            "done": np.zeros((1, n_frames), bool)}
    arrays = collect.episodes_to_shard(rec, np.zeros((1, 1, 4, 8), np.float32), np.ones(1, bool), [7],
                                       f["instruction"][0], task)
    out = os.path.join(root, task, config)
    os.makedirs(out, exist_ok=True)
    S.write_shard(os.path.join(out, "shard_00000.npz"), arrays)
    S.write_meta(out, {"format": S.FORMAT, "shards": [{"file": "shard_00000.npz"}],
                       "n_attempted": 1})  # base_asset.collect_suite reuses the dir, collects nothing


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from flax import nnx

    from graft_jax.backbone import MiniRecon, MiniReconConfig, save_backbone

    tmp = tmp_path_factory.mktemp("experiment")
    use_compile_cache(tmp_path_factory)
    for c in ("clean", "randomized"):
        write_demos(str(tmp / "data"), "touch_top", c)
    data = T.DataConfig(root=str(tmp / "data"), tasks=("touch_top",))
    run = T.train(tiny(tmp, "base", steps=2, data=data))
    asset = str(tmp / "asset")
    record = base_asset.export(run["run_dir"], asset)
    bb = MiniRecon(MiniReconConfig(width=16, num_blocks=2, num_heads=2, tap_layers=(0, 1), head_width=16),
                   rngs=nnx.Rngs(0))
    save_backbone(tmp / "backbone", bb)
    return tmp, data, run, asset, record


def test_export_is_the_trained_host_in_bf16(setup):
    import jax


    tmp, data, run, asset, record = setup
    src, dst = policy.load_policy(run["run_dir"]), policy.load_policy(asset)
    a, b = jax.tree.leaves(src.params["host"]), jax.tree.leaves(dst.params["host"])
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):  # bf16 rounding of every weight, nothing else
        x = np.asarray(x, np.float32)
        np.testing.assert_array_equal(np.asarray(y, np.float32), np.asarray(x.astype("bfloat16"), np.float32))
    assert dst.meta["frame"] == src.meta["frame"] and dst.meta["norm_stats"] == src.meta["norm_stats"]
    assert record["step"] == 2 and [s for s, _ in record["loss_curve"]] == [1, 2]
    assert json.load(open(os.path.join(asset, "base.json")))["size_bytes"] == record["size_bytes"]


# The rollouts and the diagnostics are replaced by recorders: their numbers are tested where they are computed
# (tests/test_evaluate.py, tests/test_diagnostics.py); here the experiment's own plumbing is, with both arms
# trained for real (it took 567 s with real rollouts and an unnoticed real collection; the graft arm here
# skips its graft-only stage, whose own compile tests/conftest.py's graft run covers).
COUNTS = {"base": {"clean": 1, "randomized": 0}, "graft": {"clean": 5, "randomized": 3},
          "bank_off": {"clean": 2, "randomized": 1}, "bank_shuffle": {"clean": 2, "randomized": 2}}
DIAG = os.path.join(X.ROOT, "benchmarks", "results", "screen_touch_top", "diagnostics.json")  # a real one


@pytest.mark.slow
def test_experiment_keeps_stages_and_reports_claims(setup, monkeypatch, capsys):
    tmp, data, run, asset, _ = setup
    monkeypatch.chdir(tmp)  # runs/<run> and its compile cache land in tmp
    monkeypatch.setattr(X, "ROOT", str(tmp))
    monkeypatch.setattr(X, "_enable_compile_cache", lambda path: None)  # the session's cache
    evaluated, diagnosed = [], []

    def fake_evaluate(pol, mode, tasks, configs, *, seeds, num_steps, n_exec, record_to=None, partial=None):
        evaluated.append((pol.meta["config"]["exp_name"], mode, tuple(tasks), seeds, num_steps, n_exec))
        task_seeds = list(range(3_000_000, 3_000_006))
        open(partial, "w").close()  # as E.evaluate leaves it after its first pair (the experiment removes it)
        return {c: {"per_task": {t: {"successes": COUNTS[mode][c], "n": 6, "seeds": task_seeds}
                                 for t in tasks}} for c in configs}

    def fake_diagnostics(run_dir, out, *, tasks, configs, seeds, num_steps, command):
        diagnosed.append((os.path.basename(run_dir), seeds))
        diag = json.load(open(DIAG)) | {"seeds": seeds, "tasks": list(tasks), "configs": list(configs),
                                        "checkpoint": fingerprint(X._meta(run_dir))}
        with open(out, "w") as fh:
            json.dump(diag, fh)
        return diag

    precompiled = []

    def fake_precompile(pairs, seeds, image_hw):
        precompiled.append((pairs, seeds, image_hw))
        thread = threading.Thread(target=lambda: None)
        thread.start()
        return thread

    monkeypatch.setattr(X.E, "evaluate", fake_evaluate)
    monkeypatch.setattr(X.diagnostics, "run", fake_diagnostics)
    monkeypatch.setattr(X.E, "precompile_env_fns", fake_precompile)
    args = X.ExperimentArgs(run="smoke", base=asset, data=data, backbone=str(tmp / "backbone"), steps=2,
                            graft=GraftOverrides(warmup_steps=0), batch_size=4, seeds="3000000:6",
                            num_steps=2, n_exec=4,
                            episodes=1)  # write_demos' one episode per dir: reused, nothing collected
    # --train-only base: that arm alone, no evaluation; the full run below finds it finished and keeps it.
    only = X.run_experiment(dataclasses.replace(args, train_only="base"))
    fair = tmp / "runs" / "smoke" / "base_fair" / "checkpoints"
    assert set(only["runs"]) == {"base"} and evaluated == [] and diagnosed == [] and precompiled == []
    assert sorted(os.listdir(tmp / "runs" / "smoke")) == ["base_fair"]
    fair_mtime = os.path.getmtime(fair / "2")
    capsys.readouterr()
    out = X.run_experiment(args)
    assert os.path.getmtime(fair / "2") == fair_mtime  # kept, not retrained
    printed = capsys.readouterr().out
    assert printed.count("demonstrations: reusing") == 2 and "benchmarks.data.collect" not in printed
    # Each mode scored once, on the command line's seeds, by its own arm (trained from the shipped base).
    assert evaluated == [("base_fair" if m == "base" else "graft", m, ("touch_top",), "3000000:6", 2, 4)
                         for m in X.MODES]
    assert diagnosed == [("graft", args.diagnostics_seeds)]
    # The evaluated pairs' simulator compiles were started before training, at the evaluation's settings.
    host = X._arm(args, "mini_graft", "graft", "runs/smoke", graft=args.graft).host_config()
    assert precompiled == [([("touch_top", c) for c in data.configs], "3000000:6", tuple(host.image_hw))]
    for arm in ("graft", "base_fair"):
        meta = CheckpointManager(str(tmp / "runs" / "smoke" / arm / "checkpoints")).read_meta()
        assert meta["config"]["init_from"] == asset and meta["config"]["steps"] == 2
        assert meta["config"]["optimizer"]["decay_steps"] == 2 and meta["config"]["batch_size"] == 4
    res = json.load(open(out["paths"]["results"]))
    # Claims as closed forms of the counts (n = 6 per arm): clean 5 vs 1, pooled p = 1/2, SE = 100 sqrt(1/12)
    g, b = res["summary"]["modes"]["graft"]["clean"], res["summary"]["modes"]["base"]["clean"]
    assert report.pooled_diff_se(g, b) == pytest.approx(100 * math.sqrt(0.5 * 0.5 * (1 / 6 + 1 / 6)))
    claims = res["claims"]
    assert claims[0]["claim"] == "graft - base >= 2 pooled SE on the clean average"
    # clean +66.7 / 28.9 = 2.3 SE holds; randomized +50 / sqrt(.25 .75 / 3) 25 = 2.0 SE (50 / 25 exactly)
    assert [c["holds"] for c in claims] == [True, True, True, False, False]
    text = open(out["paths"]["report"]).read()
    ro = json.load(open(DIAG))["readout"]
    assert "## The claims, checked" in text and f"bank tokens {ro['bank']['r2']:.3f}" in text
    results = tmp / "benchmarks" / "results" / "smoke"
    kept = [results / f"eval_{m}.json" for m in X.MODES] + [results / "diagnostics.json"]
    mtimes = [os.path.getmtime(f) for f in kept]
    again = X.run_experiment(args)  # nothing retrained, re-evaluated or re-diagnosed
    assert again["raw"] == out["raw"] and len(evaluated) == len(X.MODES) and len(diagnosed) == 1
    assert len(precompiled) == 1  # nothing left to evaluate: nothing compiled ahead
    assert mtimes == [os.path.getmtime(f) for f in kept]
    # A new seed range is a new evaluation: every mode again, the trained arms kept.
    later = dataclasses.replace(args, seeds="3000006:6")
    X.run_experiment(later)
    assert [e[3] for e in evaluated[len(X.MODES):]] == ["3000006:6"] * len(X.MODES)
    # A retrained graft (other weights at the same step) is evaluated and diagnosed again, as a fresh clone's
    # training next to committed results must be; the fair base's evaluation is kept.
    shutil.rmtree(tmp / "runs" / "smoke" / "graft")
    n = len(evaluated)
    X.run_experiment(dataclasses.replace(later, graft=dataclasses.replace(later.graft, lr_scale=2.0)))
    assert [e[1] for e in evaluated[n:]] == ["graft", "bank_off", "bank_shuffle"] and len(diagnosed) == 2
    # One half of a run split over two cores: `--modes base` trains and evaluates the fair base alone.
    shutil.rmtree(tmp / "runs" / "smoke" / "graft")
    n = len(evaluated)
    split = X.run_experiment(dataclasses.replace(later, seeds="3000012:6", modes=("base",)))
    assert [e[:2] for e in evaluated[n:]] == [("base_fair", "base")] and len(diagnosed) == 2
    assert not (tmp / "runs" / "smoke" / "graft").exists() and set(split["raw"]) == {"base"}
    n, k = len(precompiled), len(evaluated)
    X.run_experiment(dataclasses.replace(later, seeds="3000012:6", modes=("base",)))  # all kept: no compiles
    assert len(evaluated) == k and len(precompiled) == n


def test_eval_only_evaluates_the_shipped_arms_and_trains_nothing(setup, monkeypatch, tmp_path):
    _, data, _, asset, _ = setup
    monkeypatch.setattr(X, "ROOT", str(tmp_path))
    monkeypatch.setattr(X, "_enable_compile_cache", lambda path: None)
    monkeypatch.setattr(X.T, "train", lambda *a, **k: pytest.fail("eval_only trained an arm"))
    monkeypatch.setattr(X, "collect_suite", lambda *a, **k: pytest.fail("eval_only collected"))
    monkeypatch.setattr(X, "load_backbone", lambda path: ("backbone", path))
    evaluated, loaded, load = [], [], policy.load_policy

    def fake_evaluate(pol, mode, tasks, configs, *, seeds, num_steps, n_exec, record_to=None, partial=None):
        evaluated.append((loaded[-1], mode, seeds))
        open(partial, "w").close()  # as E.evaluate leaves it (the experiment removes it)
        return {c: {"per_task": {t: {"successes": 1, "n": 2, "seeds": [5_000_000, 5_000_001]} for t in tasks}}
                for c in configs}

    monkeypatch.setattr(X.E, "evaluate", fake_evaluate)
    monkeypatch.setattr(X.policy, "load_policy",
                        lambda run_dir, backbone=None: loaded.append(run_dir) or load(run_dir))
    args = X.ExperimentArgs(run="shipped", data=data, seeds="5000000:2", eval_only=True, budget_min=25)
    with pytest.raises(FileNotFoundError, match="eval_only: no shipped base arm of run 'shipped'"):
        X.run_experiment(dataclasses.replace(args, modes=("base",)))
    assets = tmp_path / "benchmarks" / "assets"
    for arm in ("graft", "base_fair"):  # the tiny base stands in for both arms: what is read is the plumbing
        shutil.copytree(asset, assets / f"shipped_{arm}")
    out = X.run_experiment(args)
    assert [(os.path.basename(d), m, s) for d, m, s in evaluated] == [
        ("shipped_base_fair" if m == "base" else "shipped_graft", m, "5000000:2") for m in X.MODES]
    results = tmp_path / "benchmarks" / "results" / "shipped" / "eval_only_5000000_2"
    assert out["paths"]["report"] == str(results / "report.md") and set(out["raw"]) == set(X.MODES)
    text = open(results / "report.md").read()
    assert "the shipped fair base benchmarks/assets/shipped_base_fair" in text and "Budget" not in text


@pytest.mark.parametrize("preset", ["gpu_taught", "gpu_geometry"])
def test_shipped_gpu_arms_are_their_preset_s(preset):
    """--eval-only of a shipped preset evaluates what the preset trains: the shipped arms' TrainConfigs are
    the preset's arms (run dirs aside), so the assets and the preset cannot drift apart unnoticed."""
    from graft_jax.config import config_from_dict, config_to_dict

    a = X.PRESETS[preset][1]
    a = dataclasses.replace(a, data=dataclasses.replace(a.data, max_frames=a.steps * a.batch_size))
    runs = os.path.join("runs", a.run)
    want = {"graft": X._arm(a, "mini_graft", "graft", runs, graft=a.graft, backbone=a.backbone,
                            finetune=a.finetune, keep=4),
            "base_fair": X._arm(a, "mini_base_fair", "base_fair", runs)}
    for arm, cfg in want.items():
        meta = X._meta(os.path.join(X.ROOT, "benchmarks", "assets", f"experiment_{preset}_{arm}"))
        assert meta["stored_dtype"] == "bfloat16" and meta["config"]["steps"] == 3000
        # read back as today's TrainConfig: fields added since the export take their defaults (ADDED_FIELDS)
        # and resume aside: how the run was continued across device calls, not what it trained
        stored = config_to_dict(config_from_dict(T.TrainConfig, meta["config"])) | {"resume": cfg.resume}
        assert json.loads(json.dumps(stored)) == json.loads(json.dumps(config_to_dict(cfg))), arm
    graft = want["graft"].graft
    assert (graft.attention_loss, graft.logit_gain_param, graft.center, graft.lr_scale) == (
        0.1, "log", "keys", 10.0)


@pytest.mark.parametrize("base_host, graft_host, stem, finetune, microbatches", [
    ("pi05_mini_base", "pi05_mini", None, "full", 4), ("dit_mini_base", "dit_mini", None, "full", 4),
    ("dit_mini_base", "dit_mini", (2, 2, 3), "full", 1),  # a conv stem's gradient in the scan: 1 slice
    ("dit_mini_base", "dit_mini", (2, 2, 3), "graft_only", 4)])  # a frozen host takes no stem gradient
def test_arms_take_the_recipe_of_the_base_host_family(monkeypatch, base_host, graft_host, stem, finetune,
                                                      microbatches):
    from hosts import HostOverrides

    monkeypatch.setattr(X, "_base_host", lambda base: (base_host, HostOverrides(stem_strides=stem)))
    a = X.ExperimentArgs(steps=400, finetune=finetune)
    graft = X._arm(a, "mini_graft", "graft", "runs/x", finetune=finetune)
    fair = X._arm(a, "mini_base_fair", "base_fair", "runs/x")
    assert (graft.host, fair.host) == (graft_host, base_host)
    assert graft.microbatches == microbatches  # the family preset's, or 1 for a trained conv stem
    assert fair.microbatches == (1 if stem else 4) and graft.steps == fair.steps == 400
    assert graft.host_config().image.stem_strides == (stem or ())
    assert X._arm(dataclasses.replace(a, microbatches=2), "mini_graft", "graft", "runs/x").microbatches == 2


def test_claims_closed_form():
    def mode(k_clean, k_rand, n=10):
        return {c: {"per_task": {"t": {"successes": k, "n": n}}} for c, k in (("clean", k_clean),
                                                                              ("randomized", k_rand))}

    raw = {"base": mode(2, 1), "graft": mode(9, 8), "bank_off": mode(5, 3), "bank_shuffle": mode(5, 2)}
    rows = report.claims(report.summarize_all(raw))
    holds = [r["holds"] for r in rows]
    # 70 points in each config, pooled p = 0.55 / 0.45: SE = 100 sqrt(.55 .45 .2) = 22.2, so 3.1 SE
    assert holds == [True, True, True, False, False]  # bank-shuffle ties bank-off on clean; gap 10 -> 10
    assert "22.2" in rows[0]["detail"]


def test_seed_ranges():
    from benchmarks.tasks.seeds import demo_seeds, resolve_seeds

    assert resolve_seeds("touch_top", "clean", "3000000:3") == [3_000_000, 3_000_001, 3_000_002]
    assert len(resolve_seeds("touch_top", "clean")) == 20
    for bad in ("12:3", "3000000", "3000000:0", "a:b"):
        with pytest.raises(ValueError, match="seeds"):
            resolve_seeds("touch_top", "clean", bad)
    with pytest.raises(ValueError, match="seed_start"):
        demo_seeds("touch_top", "clean", 2_999_990, 20)
    # the demonstrations' own scenes, for a fit check: the seeds collection gave them
    assert resolve_seeds("touch_top", "clean", "demos:0:3") == [0, 1, 2]
    assert resolve_seeds("touch_top", "clean", "demos:256:2") == [256, 257]  # collect --episodes 258: last 2
    for bad in ("demos:3", "demos:0:0", "demos:2999999:2"):
        with pytest.raises(ValueError, match="^seeds"):
            resolve_seeds("touch_top", "clean", bad)


def test_resumed_curve_drops_replaced_steps_and_sums_walls():
    log = [{"step": 1, "loss": 2.0, "wall_s": 5.0}, {"step": 2, "loss": 1.5, "wall_s": 9.0},
           {"step": 3, "loss": 1.2, "wall_s": 12.0},  # killed after its step-2 checkpoint
           {"step": 3, "loss": 1.1, "wall_s": 4.0}, {"step": 4, "loss": 1.0, "wall_s": 7.0},
           {"step": 4, "invariant_passed": True}]
    curve, wall = base_asset._resumed_curve(log)
    assert curve == [[1, 2.0], [2, 1.5], [3, 1.1], [4, 1.0]] and wall == 12.0 + 7.0


def test_openloop_references_match_numpy(setup, tmp_path):
    from benchmarks.analysis import openloop
    from benchmarks.data import loader as reader

    _, data, run, _, _ = setup
    out = openloop.run(openloop.OpenLoopArgs(run_dir=run["run_dir"], frames=4, num_steps=2,
                                             out=str(tmp_path / "o.json")))

    horizon = policy.host_config("pi05_tiny_base").horizon  # the tiny run's host (tests.test_train.tiny)
    fr = reader.load_frames(data.root, tasks=("touch_top",), configs=("clean",), horizon=horizon)
    idx = np.random.default_rng(0).choice(len(fr["state"]), 4, replace=False)
    want = np.linalg.norm(fr["state"][idx, :3] - fr["actions"][idx, 0, :3], axis=1).mean() * 100
    assert out["cm_to_expert"]["state"] == pytest.approx(want, rel=1e-6)
    grip = fr["actions"][idx, :horizon, 3]  # the left gripper command; holding the state's is the reference
    assert out["left_gripper_abs_error"]["state"] == pytest.approx(
        np.abs(fr["state"][idx, 3, None] - grip).mean(), rel=1e-6, abs=1e-9)
    assert out["left_gripper_abs_error"]["switching_frames"] == int((np.ptp(grip, axis=1) > 0.5).sum())
    assert out["cm_moved"]["both"] > 0 and json.load(open(tmp_path / "o.json"))["args"]["frames"] == 4
    # a run of one task swaps in the registry's next instruction (sorted names wrap to the first)
    assert out["other_task"] == "handover" and out["cm_moved"]["other_instruction"] > 0


def test_collect_suite_runs_at_most_workers_and_names_a_failed_dir(tmp_path, monkeypatch):
    """Pending datasets are collected in this process, `workers` at a time (sharing its compiles); a
    complete one is reused; a failure names its dir."""
    lock, live, peak, started = threading.Lock(), [0], [0], []
    both = threading.Barrier(2, timeout=30)  # the first two run at once, or this times out

    def fake_collect(args):
        os.makedirs(args.out, exist_ok=True)  # as collect does
        with lock:
            started.append(args)
            live[0] += 1
            peak[0] = max(peak[0], live[0])
            first_two = len(started) <= 2
        if first_two and "handover" not in args.out:
            both.wait()
        with lock:
            live[0] -= 1
        if "handover" in args.out:
            raise OSError("disk full")
        S.write_meta(args.out, {"format": S.FORMAT, "n_attempted": args.episodes, "shards": []})

    monkeypatch.setattr(base_asset.collect, "collect", fake_collect)
    root = str(tmp_path)
    os.makedirs(os.path.join(root, "touch_top", "clean"))
    S.write_meta(os.path.join(root, "touch_top", "clean"), {"format": S.FORMAT, "n_attempted": 5})
    base_asset.collect_suite(root, ("touch_top", "stack_on"), ("clean", "randomized"), 5, 2, workers=2)
    assert sorted(os.path.relpath(a.out, root) for a in started) == [
        "stack_on/clean", "stack_on/randomized", "touch_top/randomized"]
    assert peak[0] == 2 and all(base_asset._collected(a.out) == 5 for a in started)
    # 5 episodes at batch <= 2: 3 equal shards of 2 (one compiled shape); the image size of the suite
    assert {(a.episodes, a.batch, a.height, a.width) for a in started} == {(5, 2, 72, 96)}
    assert started[0].command().startswith("python -m benchmarks.data.collect --task ")
    with pytest.raises(RuntimeError, match="handover/clean failed: OSError: disk full"):
        base_asset.collect_suite(root, ("handover",), ("clean",), 4, 2, workers=2)


def test_budget_line_checks_the_stage_total():
    rows = [{"stage": "a", "wall_s": 600.0, "cpu_s": 1.0}, {"stage": "b", "wall_s": 300.0, "cpu_s": 1.0}]
    assert "took 15.0 min, within it" in X.budget_line(rows, 15)
    assert "took 15.0 min, over it by 1.0 min" in X.budget_line(rows, 14)
    assert X.budget_line(rows, None) == ""
    assert demo.to_experiment(demo.DemoArgs()).budget_min == 15  # the issue's 15 minutes
    assert demo.to_experiment(demo.DemoArgs(fast=True)).budget_min is None
    assert X.PRESETS["cpu"][1].budget_min == 180 and X.PRESETS["gpu"][1].budget_min == 25


def test_demo_evaluates_the_shipped_gpu_arms_on_its_own_tasks_and_seeds():
    a = demo.DemoArgs()
    own, shipped = demo.to_experiment(a), demo.shipped_experiment(a)
    assert shipped.eval_only and shipped.run == "experiment_gpu_taught" and shipped.modes == ("base", "graft")
    # the issue's floor: >= 3 tasks x >= 30 seeds per config, the demo's own (so the two tables pair)
    assert shipped.eval_tasks == own.data.tasks == demo.DEMO_TASKS
    assert shipped.seeds == own.seeds == "4000000:30"
    assert shipped.data.configs == ("clean", "randomized") and shipped.diagnostics_seeds is None
    assert shipped.results_dir.endswith("benchmarks/results/demo/shipped_experiment_gpu_taught")
    for arm in ("graft", "base_fair"):  # what it evaluates is shipped
        assert os.path.isdir(os.path.join(X.ROOT, "benchmarks", "assets", f"experiment_gpu_taught_{arm}"))
    assert demo.shipped_machine("experiment_gpu_taught").startswith("vm: 16 CPUs, gpu NVIDIA H100")
    assert "3000 steps x 128" in demo.shipped_machine("experiment_gpu_taught")
    assert demo.shipped_experiment(demo.DemoArgs(fast=True)) is None
    assert demo.shipped_experiment(demo.DemoArgs(shipped=None)) is None


def test_build_command_drops_the_stage():
    assert base_asset._build_command(["cpu", "--stage", "export"]) == (
        "python -m benchmarks.run.base_asset cpu")
    assert base_asset._build_command(["gpu", "--stage=train", "--seeds", "1:2"]) == (
        "python -m benchmarks.run.base_asset gpu --seeds 1:2")


# benchmarks.run.ablate: arm -> successes per config of 6 episodes, and a per-episode goal error (cm) offset
ABLATE = {"graft": (5, 3, 0.0), "bank_off": (2, 1, 1.0), "other_backbone": (4, 3, 0.5),
          "fair_base": (1, 0, 2.0)}


@pytest.mark.slow
def test_ablate_sweep_trains_each_arm_once_shares_compiles_and_reports(setup, monkeypatch, capsys, request):
    import jax

    from benchmarks.run import ablate as A
    from graft_jax.backbone import MiniRecon, MiniReconConfig, save_backbone

    tmp, data, run, asset, _ = setup
    monkeypatch.chdir(tmp)
    for mod in (X, A):
        monkeypatch.setattr(mod, "ROOT", str(tmp))
    monkeypatch.setattr(A, "_enable_compile_cache", lambda path: None)  # the session's cache (setup's)
    # An arm that differs from the reference only in its backbone's weights (same shapes): no traced change,
    # so its step must come from the reference's compile (as backbone_random's does).
    from flax import nnx
    other = MiniRecon(MiniReconConfig(width=16, num_blocks=2, num_heads=2, tap_layers=(0, 1), head_width=16),
                      rngs=nnx.Rngs(1))
    save_backbone(tmp / "backbone_other", other)
    arms = {"graft": A.ARMS["graft"], "bank_off": A.ARMS["bank_off"], "fair_base": A.ARMS["fair_base"],
            "other_backbone": A.Arm("another backbone", train={"backbone": str(tmp / "backbone_other")})}
    monkeypatch.setattr(A, "ARMS", arms)
    evaluated = []

    def fake_evaluate(pol, mode, tasks, configs, *, seeds, num_steps, n_exec, record_to=None, partial=None):
        name = "bank_off" if mode == "bank_off" else {"base_fair": "fair_base"}.get(
            pol.meta["config"]["exp_name"], pol.meta["config"]["exp_name"])
        evaluated.append((name, mode, pol.meta["config"]["backbone"], seeds))
        open(partial, "w").close()
        k_clean, k_rand, cm = ABLATE[name]
        s = list(range(3_000_000, 3_000_006))
        return {c: {"per_task": {t: {"successes": k, "n": 6, "seeds": s,
                                     "goal_error_cm": [cm + 0.1 * i * i for i in range(6)]} for t in tasks}}
                for c, k in (("clean", k_clean), ("randomized", k_rand)) if c in configs}

    monkeypatch.setattr(X.E, "evaluate", fake_evaluate)
    # 3 steps: a schedule no other test compiled, so the reference's compiles are new and cached here
    x = X.ExperimentArgs(base=asset, data=data, backbone=str(tmp / "backbone"), steps=3,
                         graft=GraftOverrides(warmup_steps=0), batch_size=4, seeds="3000000:6", num_steps=2,
                         n_exec=4, episodes=1, diagnostics_seeds=None)
    args = A.AblateArgs(run="ablate_smoke", experiment=x,
                        arms=("graft", "fair_base", "bank_off", "other_backbone"))
    cache = jax.config.jax_compilation_cache_dir
    # every compile cached, however fast: at the session's 0.5 s floor a compile near it could be kept for
    # one arm and not the other on a loaded machine
    floor = jax.config.jax_persistent_cache_min_compile_time_secs
    request.addfinalizer(lambda: jax.config.update("jax_persistent_cache_min_compile_time_secs", floor))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    n_cached = len(os.listdir(cache))
    # Shard 0/2 (graft, bank_off): trains and evaluates its arms; the report waits for the other shard's.
    first = A.run_sweep(dataclasses.replace(args, shard="0/2"))
    assert first["missing"] == ["fair_base", "other_backbone"]
    assert sorted(first["raw"]) == ["bank_off", "graft"]
    assert sorted(os.listdir(tmp / "runs" / "ablate_smoke")) == ["graft", "taps"]  # taps: the graft's, cached
    # Where the sweep stands: the kept arms' report, nothing trained or evaluated
    n_evaluated = len(evaluated)
    part = A.run_sweep(dataclasses.replace(args, report_partial=True))
    assert len(evaluated) == n_evaluated and part["missing"] == ["fair_base", "other_backbone"]
    assert sorted(part["summary"]) == ["bank_off", "graft"]
    assert part["summary"]["bank_off"]["clean"]["diff"] == pytest.approx(100 * (2 - 5) / 6)
    assert "(partial: 2 of 4 arms; not yet evaluated: fair_base, other_backbone)" in open(
        part["paths"]["report"]).read()
    assert sorted(os.listdir(tmp / "runs" / "ablate_smoke")) == ["graft", "taps"]
    assert len(os.listdir(cache)) > n_cached  # the reference compiled and cached
    cached = set(os.listdir(cache))
    A.run_sweep(dataclasses.replace(args, arms=("graft", "other_backbone")))  # the backbone arm alone
    new = set(os.listdir(cache)) - cached
    assert not new, new  # its step, taps and evaluation: the reference's compiles
    out = A.run_sweep(dataclasses.replace(args, shard="1/2"))
    assert "missing" not in out
    backbones = {name: bb for name, _, bb, _ in evaluated}
    assert backbones["other_backbone"] == str(tmp / "backbone_other")
    assert backbones["graft"] == str(tmp / "backbone")
    assert sorted(n for n, *_ in evaluated) == ["bank_off", "fair_base", "graft", "other_backbone"]
    for name in ("graft", "fair_base", "other_backbone"):  # one base, one data, one schedule
        meta = CheckpointManager(str(tmp / "runs" / "ablate_smoke" / name / "checkpoints")).read_meta()
        assert meta["config"]["init_from"] == asset and meta["config"]["steps"] == 3
        assert meta["config"]["data"]["root"] == data.root and meta["config"]["batch_size"] == 4
    # Differences and pooled SEs as closed forms of the counts: clean 2 vs 5 of 6, pooled p = 7/12
    s = out["summary"]
    assert s["bank_off"]["clean"]["diff"] == pytest.approx(100 * (2 - 5) / 6)
    p = 7 / 12
    assert s["bank_off"]["clean"]["pooled_se"] == pytest.approx(100 * math.sqrt(p * (1 - p) * (2 / 6)))
    assert s["fair_base"]["clean"]["goal_error_paired"]["mean"] == pytest.approx(2.0)  # a constant offset
    assert s["fair_base"]["clean"]["goal_error_paired"]["se"] == pytest.approx(0.0, abs=1e-9)
    text = open(out["paths"]["report"]).read()
    assert "| bank_off |" in text and "-50.0 ±" in text and "## Reading" in text
    assert os.path.exists(out["paths"]["figure"])
    # Everything kept: a rerun retrains and re-evaluates nothing.
    n = len(evaluated)
    again = A.run_sweep(args)
    assert len(evaluated) == n and again["raw"] == out["raw"]
    # A checkout without runs/ (a new session's) keeps the committed evaluations of the same recipes: it
    # trains nothing and reports the same; an arm whose recipe changed is trained and evaluated again.
    shutil.rmtree(tmp / "runs" / "ablate_smoke")
    fresh = A.run_sweep(args)
    assert len(evaluated) == n and fresh["raw"] == out["raw"] and not (tmp / "runs" / "ablate_smoke").exists()
    arms["other_backbone"] = dataclasses.replace(arms["other_backbone"],
                                                 graft={"p_drop": 0.0})
    A.run_sweep(args)
    assert [e[0] for e in evaluated[n:]] == ["other_backbone"]
    assert sorted(os.listdir(tmp / "runs" / "ablate_smoke")) == ["other_backbone", "taps"]


def test_ablate_predicted_depth_arm_gets_its_depth_with_the_taps_from_its_own_cache(setup, monkeypatch):
    """The predicted-depth arm's taps and depth come from one encoder pass, cached in a directory of their
    own, and reach train, which then computes neither again; the random-init backbone's cache is not the
    reference's (both once lived in runs/taps/<basename>, each overwriting the other's)."""
    from benchmarks.run import ablate as A

    tmp, data, _, asset, _ = setup
    monkeypatch.chdir(tmp)
    for mod in (X, A):
        monkeypatch.setattr(mod, "ROOT", str(tmp))
    monkeypatch.setattr(A, "_enable_compile_cache", lambda path: None)
    got = {}

    class Stop(Exception):
        pass

    def fake_train(cfg, frames, **kw):
        got.update(kw, frames=len(frames["state"]))
        raise Stop

    monkeypatch.setattr(T, "train", fake_train)
    x = X.ExperimentArgs(base=asset, data=data, backbone=str(tmp / "backbone"), steps=3,
                         graft=GraftOverrides(warmup_steps=0), batch_size=4, seeds="3000000:6", num_steps=2,
                         n_exec=4, episodes=1, diagnostics_seeds=None)
    args = A.AblateArgs(run="ablate_depth", experiment=x, arms=("graft", "depth_predicted"), shard="1/2")
    with pytest.raises(Stop):
        A.run_sweep(args)
    depth, taps = got["predicted_depth"], got["taps"]
    assert depth.ndim == 4 and depth.shape[0] == got["frames"] == taps[0].shape[0]
    assert depth.dtype == np.float32 and np.all(np.isfinite(depth)) and float(depth.min()) > 0
    runs = str(tmp / "runs" / "ablate_depth")
    assert sorted(os.listdir(os.path.join(runs, "taps"))) == ["backbone_depth"]
    assert A.taps_cache_dir(runs, "random:a/minirecon_cpu", False) == os.path.join(runs, "taps",
                                                                                  "random_minirecon_cpu")
    assert A.taps_cache_dir(runs, "a/minirecon_cpu/", False) == os.path.join(runs, "taps", "minirecon_cpu")


def test_ablate_args_name_bad_arms_and_shards():
    from benchmarks.run import ablate as A

    bad = ((dict(arms=("graft", "nope")), "arms"), (dict(arms=("no_dropout",)), "arms"),
           (dict(arms=("bank_off",)), "arms"), (dict(shard="2/2"), "shard"), (dict(shard="a"), "shard"))
    for kw, field in bad:
        with pytest.raises(ValueError, match=f"^{field}"):
            A.AblateArgs(**kw)
    assert A.my_arms(A.AblateArgs(arms=("graft", "bank_off", "lora"), shard="1/2")) == ["bank_off"]
    # every arm is one switch on the reference recipe: the same steps, data and base
    a = A.AblateArgs()
    ref = A.arm_config(a, "graft", "runs/x")
    for name, arm in A.ARMS.items():
        if not arm.trains or arm.recipe != "mini_graft":
            continue
        cfg = A.arm_config(a, name, "runs/x")
        changed = {f.name for f in dataclasses.fields(cfg) if getattr(cfg, f.name) != getattr(ref, f.name)}
        expected = {k for k, v in arm.train.items() if getattr(ref, k) != v}
        expected |= {"host_overrides"} if arm.host else set()
        expected |= {"graft"} if arm.graft else set()
        expected |= {"steps", "optimizer", "save_interval"} if arm.steps else set()
        assert changed - {"exp_name"} == expected, name
        graft = {f.name for f in dataclasses.fields(cfg.graft)
                 if getattr(cfg.graft, f.name) != getattr(ref.graft, f.name)}
        assert graft == {k for k, v in arm.graft.items() if getattr(ref.graft, k) != v}, name


def test_ablate_paired_success_and_the_holm_family_closed_form():
    """The report's paired success (points) and cm differences equal a float64 NumPy reference over the same
    seeds, and the family of paired tests carries Holm's adjusted p (a closed form on 4 p-values)."""
    from benchmarks.analysis import report as R
    from benchmarks.run import ablate as A

    assert R.holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert R.z_two_sided_p(1.959963984540054) == pytest.approx(0.05)

    def arm(success, cm):
        return {"per_task": {"touch_top": {"successes": int(sum(success)), "n": len(success),
                                           "seeds": list(range(len(success))), "success": success,
                                           "goal_error_cm": cm}}}

    ref = ([1, 1, 0, 0, 1], [1.0, 2.0, 3.0, 4.0, 0.5])
    off = {"clean": ([0, 1, 0, 0, 0], [2.0, 3.0, 4.0, 5.5, 3.0]), "randomized": ([1, 1, 0, 1, 1], ref[1])}
    raw = {"graft": {c: arm(*ref) for c in R.CONFIGS}, "bank_off": {c: arm(*off[c]) for c in R.CONFIGS}}
    s = A.summarize(raw)
    for c in R.CONFIGS:
        for i, metric, scale in ((0, "success_paired", 100.0), (1, "goal_error_paired", 1.0)):
            d = scale * (np.asarray(off[c][i], np.float64) - np.asarray(ref[i], np.float64))
            got = s["bank_off"][c][metric]
            assert got["mean"] == pytest.approx(d.mean())
            assert got["se"] == pytest.approx(d.std(ddof=1) / np.sqrt(d.size))
    assert s["bank_off"]["clean"]["success_paired"]["arm_lost"] == 2  # fails where the graft succeeded
    rows = A.family(s)
    assert [(r["config"], r["metric"]) for r in rows] == [
        ("clean", "success_paired"), ("clean", "goal_error_paired"),
        ("randomized", "success_paired"), ("randomized", "goal_error_paired")]
    assert rows[3]["z"] == 0.0 and rows[3]["p"] == 1.0  # identical goal errors: no difference at all
    z = [r["z"] for r in rows]
    p = [math.erfc(abs(v) / math.sqrt(2)) for v in z]
    assert [r["p_holm"] for r in rows] == pytest.approx(R.holm(p))
    # clean cm: +1.40 +- 0.29 cm over 5 pairs (z 4.8), the one test Holm keeps among the 4
    assert [r["separated_holm"] for r in rows] == [False, True, False, False]
    assert "1 reach |z| ≥ 2" in A.reading(s) and "bank_off clean cm" in A.reading(s)


def test_ablate_oracle_arms_and_their_reading():
    """The oracle arms' recipes (issue 38): oracle_attention is the graft with the host's oracle
    "attention"; oracle_token is the fair base with the oracle token. The reading compares them with the
    fair base per config and names the broken link by the issue's rule."""
    from benchmarks.analysis import report as R
    from benchmarks.run import ablate as A

    assert A.ARMS["oracle_attention"].host == {"oracle": "attention"} and A.ARMS["oracle_attention"].trains
    tok = A.ARMS["oracle_token"]
    assert (tok.recipe, tok.mode, tok.host) == ("mini_base_fair", "base", {"oracle": "token"})
    x = A.AblateArgs().experiment
    cfg = A._with_host(T.TrainConfig(host="dit_mini_base", backbone=None), tok.host)
    assert cfg.host_config().oracle == "token" and x.seeds.startswith("4000000")
    assert A.PRESETS["validation"][1].experiment.seeds.startswith("3000000")  # recipes: validation seeds
    # make ablate (cpu) keeps its 19 arms; the validation preset runs issue 38's arms too
    assert "oracle_token" not in A.AblateArgs().arms and A.AblateArgs().arms[-1] == "graft_seed1"
    assert {"oracle_token", "oracle_attention", "selection", "attention_loss", "pooled_bank"} <= set(
        A.PRESETS["validation"][1].arms)
    assert set(A.SELECTION_ARMS) <= set(A.PRESETS["validation"][1].arms) - set(A.AblateArgs().arms)
    long = A._longer(cfg, 1500)  # the 1500-step arms: the schedule and the saves stretched, nothing else
    assert (long.steps, long.optimizer.decay_steps, long.save_interval) == (1500, 1500, 375)
    assert dataclasses.replace(long, steps=cfg.steps, optimizer=cfg.optimizer,
                               save_interval=cfg.save_interval) == cfg and A._longer(cfg, None) is cfg
    assert A.ARMS["oracle_token_1500"].host == tok.host and A.ARMS["fair_base_1500"].steps == 1500

    def arm(success, cm):
        return {"per_task": {"touch_top": {"successes": int(sum(success)), "n": len(success),
                                           "seeds": list(range(len(success))), "success": success,
                                           "goal_error_cm": cm}}}

    base = ([0, 1, 0, 0, 1, 0], [3.0, 1.0, 4.0, 5.0, 1.0, 6.0])
    closer = ([0, 1, 0, 0, 1, 0], [1.0, 0.0, 2.1, 3.0, 0.0, 3.9])  # ~2 cm closer on every episode
    raw = {n: {c: arm(*base) for c in R.CONFIGS} for n in ("graft", "fair_base", "oracle_attention")}
    raw["oracle_token"] = {c: arm(*closer) for c in R.CONFIGS}
    text = A.oracle_reading(raw)
    assert text.count("does not carry it") == 2 and "oracle_token: +0.0 points" in text
    raw["oracle_attention"] = raw["oracle_token"]
    assert A.oracle_reading(raw).count("both oracles pay") == 2
    raw["oracle_token"] = raw["fair_base"]
    assert A.oracle_reading(raw).count("where the raw offsets as a new token do not") == 2
    raw["oracle_attention"] = raw["fair_base"]
    assert A.oracle_reading(raw).count("do not reward geometry") == 2
    raw["graft"] = {c: arm(base[0], [x + 1.0 for x in base[1]]) for c in R.CONFIGS}  # 1 cm farther
    text = A.oracle_reading(raw)
    assert "graft: +0.0 points" in text and text.count("below the fair") == 2
    assert A.oracle_reading({"graft": raw["graft"]}) == ""


def test_selection_arms_reach_the_graft_config():
    """Each selection candidate's TrainConfig switches land in the GraftConfig the run builds."""
    from benchmarks.run import ablate as A

    def graft(name):
        g = GraftOverrides(**A.ARMS[name].graft)
        cfg = T.TrainConfig(host="dit_mini", backbone=None, graft=g, **A.ARMS[name].train)
        return cfg.host_config().graft

    ref, log, keys, sel = graft("graft"), graft("log_gain"), graft("center_keys"), graft("selection")
    assert (ref.logit_gain_param, ref.logit_gain_init, ref.logit_gain_max) == ("linear", 3.0, 8.0)
    assert (ref.center_keys, ref.bank.center_sample) == (False, True)
    assert (log.logit_gain_param, log.logit_gain_init, log.logit_gain_max) == ("log", 10.0, 100.0)
    assert (keys.center_keys, keys.bank.center_sample) == (True, False) and keys.logit_gain_param == "linear"
    assert (sel.logit_gain_param, sel.center_keys, sel.bank.center_sample) == ("log", True, False)
    assert A.ARMS["selection"].graft["lr_scale"] == 10.0 == A.ARMS["graft_lr10"].graft["lr_scale"]
    assert (ref.attention_loss, graft("attention_loss").attention_loss) == (0.0, 0.01)
    # the pooled bank: the same 18 x 24 taps (the backbone's grid), a 9 x 12 bank; nothing else changes
    pool = graft("pooled_bank")
    assert (pool.bank.tap_pool, pool.bank.grid_hw, pool.bank.tap_grid_hw) == (2, (9, 12), (18, 24))
    assert (ref.bank.tap_pool, ref.bank.grid_hw) == (1, (18, 24)) and "pooled_bank" in A.SELECTION_ARMS
    unpooled = dataclasses.replace(pool.bank, grid_hw=ref.bank.grid_hw, tap_pool=1)
    assert dataclasses.replace(pool, bank=unpooled) == ref
    both = graft("pooled_attention_loss")  # the pooled bank and the weight-0.1 loss, nothing else
    assert dataclasses.replace(both, attention_loss=0.0) == pool and both.attention_loss == 0.1
    # the geometric bias: alone on the reference, and on the selection arm (nothing else changes)
    assert graft("geometric_bias") == dataclasses.replace(ref, geometric_bias=True)
    assert graft("selection_geometric_bias") == dataclasses.replace(sel, geometric_bias=True)
    assert not ref.geometric_bias and not sel.geometric_bias
    with pytest.raises(ValueError, match="logit_gain_init"):
        T.TrainConfig(host="dit_mini", backbone=None, graft=GraftOverrides(logit_gain_init=10.0))  # > clamp 8
