"""graft_jax.invariant and the graft of a checkpoint (graft_jax.train.load_graft): the checker's numbers, its
CLI on fresh params and on checkpoints of the one (training-run) format: strict passes, paper drift is
reported, a biased graft under the strict criterion exits 1, a bfloat16 graft is checked in bfloat16, a
run trained by benchmarks.run.train is read as it was written, a truncated checkpoint's refusal is the last
line the CLI prints; and strict loading of the graft."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from graft_jax.config import config_to_dict, preset
from graft_jax.geometry import FrameParams
from graft_jax.invariant import check_invariant, main, random_graft
from graft_jax.train import CheckpointManager, TrainState, load_graft

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MINI = preset("mini")
FRAME = FrameParams(
    centre=jnp.array([-0.0222, 0.0967, 0.7403]),
    scale=jnp.array(0.5198),
    hand_centres=jnp.zeros((2, 3)),
    hand_scales=jnp.full((2,), 0.2),
)


def save_run(run_dir, graft, cfg, *, graft_cfg=None, config=None, extra=None) -> str:
    """A run dir whose checkpoint holds only the "graft" group (the Graft under the host's `graft` key,
    as hosts.pi05 stores it; `extra`: more groups beside it) and the meta the invariant reads; written
    by the trainer's manager."""
    params = {"graft": {"graft": nnx.state(graft, nnx.Param)}, **(extra or {})}
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state={}, rng=jax.random.PRNGKey(0))
    graft_cfg = config_to_dict(cfg) if graft_cfg is None else graft_cfg
    meta = {"config": config or {}, "host_config": {"graft": graft_cfg}, "frame": json.loads(FRAME.to_json()),
            "norm_stats": {}, "data_position": 0}
    CheckpointManager(os.path.join(run_dir, "checkpoints")).save(state, meta)
    return str(run_dir)


def test_check_invariant_numbers_on_random_strict_weights():
    report = check_invariant(random_graft(MINI, 0), MINI, jax.random.key(0), batch=3, tokens=4)
    assert report.criterion == "strict" and report.passed and len(report.blocks) == MINI.num_blocks
    for b in report.blocks:
        assert b.max_abs_zero == 0.0 and b.bitwise_zero and b.min_norm_nonzero > 1e-3
    assert report.drift == 0.0 and report.dtype == "float32"


def test_check_invariant_accepts_a_state_and_fails_on_biases():
    cfg = dataclasses.replace(MINI, mode="paper")
    state = nnx.state(random_graft(cfg, 1))  # random (nonzero) biases on the bank-dependent paths
    strict = check_invariant(state, cfg, jax.random.key(0), criterion="strict")
    paper = check_invariant(state, cfg, jax.random.key(0))
    assert not strict.passed and paper.passed  # paper mode reports drift, it does not fail
    assert all(b.max_abs_zero > 1e-3 and not b.bitwise_zero for b in strict.blocks)
    assert paper.drift == strict.drift > 1e-3


# paper slow: its criterion on a checkpoint is the next test's (make test), each mode is its own compile
@pytest.mark.parametrize("mode", ["strict", pytest.param("paper", marks=pytest.mark.slow)])
def test_cli_fresh_params(mode, capsys):
    """Fresh (initialised) params: both modes give Delta == 0 with zero banks (paper biases init at 0)."""
    assert main(["--preset", "mini", "--mode", mode, "--tokens", "4"]) == 0
    out = capsys.readouterr().out
    assert f"criterion {mode}: PASS (max drift with zero banks 0.000e+00) in float32" in out
    assert out.count(" ok") == MINI.num_blocks


def test_cli_checkpoints_strict_paper_and_broken(tmp_path, capsys):
    strict_dir = save_run(tmp_path / "strict", random_graft(MINI, 2), MINI)
    paper_cfg = dataclasses.replace(MINI, mode="paper")
    paper_dir = save_run(tmp_path / "paper", random_graft(paper_cfg, 3), paper_cfg)  # nonzero biases

    assert main(["--checkpoint", strict_dir, "--step", "0"]) == 0
    out = capsys.readouterr().out
    assert "step 0 (mode strict, 2 blocks, float32 params)" in out and "criterion strict: PASS" in out
    assert main(["--checkpoint", paper_dir]) == 0  # drift reported, exit 0
    out = capsys.readouterr().out
    drift = float(out.split("max drift with zero banks ")[1].split(")")[0])
    assert "criterion paper: PASS" in out and out.count(" drift\n") == MINI.num_blocks and drift > 1e-3
    assert main(["--checkpoint", paper_dir, "--mode", "strict"]) == 1  # a violation is reachable
    assert "VIOLATION" in capsys.readouterr().out
    with pytest.raises(ValueError, match=r"step 3 not found \(steps: \[0\]\)"):
        main(["--checkpoint", strict_dir, "--step", "3"])


def ballast(mb: int = 32) -> dict:
    """A parameter group of `mb` MiB of random float32 (1024 x 1024 arrays): its reads are still in flight
    when a small truncated array fails, as in a checkpoint of real size (a tiny one's reads all end first)."""
    r = np.random.default_rng(0)
    return {f"w{i}": jnp.asarray(r.standard_normal((1024, 1024)), jnp.float32) for i in range(mb // 4)}


def truncate_array_files(run_dir, *, spare_largest: bool = True) -> None:
    """Halve every orbax data file of the run's checkpoint but the largest (the ballast's reads go on while
    a small array's read fails). A restore of some groups (the graft's; load_policy's host groups, without
    the ballast) may find all of their arrays in the spared file (OCDBT packs arrays into files as its
    writers finish), so `spare_largest=False` empties every file instead."""
    files = sorted((Path(run_dir) / "checkpoints").rglob("ocdbt.process_0/d/*"),
                   key=lambda f: f.stat().st_size)
    assert len(files) > 2
    for f in files[:-1] if spare_largest else files:
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2] if spare_largest else b"")


def refused_last(cmd: list[str], run_dir, step: int) -> str:
    """Run a CLI on a truncated run: it fails, and its stderr ends with the refusal (the checkpoint, the
    step, the entry; nothing printed after it: no traceback of orbax's reads ending after the refusal)."""
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    args = cmd if cmd[0] == "-c" else ["-m", *cmd]  # a module and its arguments, or -c CODE
    res = subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode != 0, res.stdout[-2000:]
    lines = [x for x in res.stderr.splitlines() if x.strip()]
    where = os.path.join(run_dir, "checkpoints")
    refusal = f"ValueError: checkpoint {where} step {step}: cannot read its arrays (entry "
    assert lines and lines[-1].startswith(refusal), res.stderr[-4000:]
    assert "a file is missing, truncated or corrupt" in lines[-1]
    assert sum(x.startswith(refusal) for x in lines) == 1  # once, and last
    for noise in ("Event loop is closed", "Exception ignored"):
        assert noise not in res.stderr, res.stderr[-4000:]
    return lines[-1]


def test_cli_refusal_of_a_truncated_checkpoint_is_the_last_line(tmp_path):
    """python -m graft_jax.invariant --checkpoint on a run with emptied array files: orbax's reads of the
    graft's other arrays end before the refusal is raised, so nothing prints after it (they printed
    `RuntimeError: Event loop is closed` and `Exception ignored in <coroutine>` tracebacks after it)."""
    run = save_run(tmp_path / "run", random_graft(MINI, 2), MINI)
    truncate_array_files(run, spare_largest=False)  # it reads only the graft's group: none may be spared
    refused_last(["graft_jax.invariant", "--checkpoint", run], run, 0)


def test_bfloat16_graft_is_checked_in_bfloat16(tmp_path, capsys):
    """The saved dtype drives the graft's dtype and its inputs: bf16 weights are checked in bf16 (not
    upcast to f32), and f32 weights of a run that computed in bf16 (meta config dtype) in bf16."""
    g = random_graft(MINI, 5, dtype=jnp.bfloat16)
    loaded, _, _ = load_graft(save_run(tmp_path / "bf16", g, MINI))
    assert loaded.dtype == jnp.bfloat16
    assert {x.dtype for x in jax.tree.leaves(nnx.state(loaded))} == {jnp.dtype(jnp.bfloat16)}
    rep = check_invariant(loaded, MINI, 0)
    assert rep.dtype == "bfloat16" and rep.passed
    assert all(b.max_abs_zero == 0.0 and b.bitwise_zero for b in rep.blocks)  # exact in bf16 too
    # The same weights upcast and computed in f32 give other norms: the check above ran in bf16.
    f32 = check_invariant(jax.tree.map(lambda x: x.astype(jnp.float32), nnx.state(g)), MINI, 0)
    bf, ff = (np.array([b.min_norm_nonzero for b in r.blocks]) for r in (rep, f32))
    assert f32.dtype == "float32" and not np.array_equal(bf, ff)
    np.testing.assert_allclose(bf, ff, rtol=0.05)  # bf16 rounding (8 mantissa bits), nothing else
    assert main(["--checkpoint", str(tmp_path / "bf16")]) == 0
    out = capsys.readouterr().out
    assert "bfloat16 params" in out and "PASS (max drift with zero banks 0.000e+00) in bfloat16" in out

    mixed_run = save_run(tmp_path / "mixed", random_graft(MINI, 5), MINI, config={"dtype": "bfloat16"})
    mixed, _, _ = load_graft(mixed_run)
    assert mixed.dtype == jnp.bfloat16 and jax.tree.leaves(nnx.state(mixed))[0].dtype == jnp.float32


def test_load_graft_roundtrip_and_strict_loading(tmp_path):
    g = random_graft(MINI, 4)
    g2, cfg2, frame2 = load_graft(save_run(tmp_path / "ok", g, MINI))
    assert cfg2 == MINI and g2.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(frame2.centre), np.asarray(FRAME.centre, np.float32))
    for a, b in zip(jax.tree.leaves(nnx.state(g)), jax.tree.leaves(nnx.state(g2)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    cfg_json = config_to_dict(MINI)
    variants = {
        "more_blocks": (cfg_json | {"num_blocks": 3}, r"missing parameters \(\d+\): graft/graft/blocks/2/"),
        "fewer_blocks": (cfg_json | {"num_blocks": 1}, r"extra parameters \(\d+\): graft/graft/blocks/1/"),
        "bad_field": (cfg_json | {"spatial_no_bias": True}, r"unknown config fields \['spatial_no_bias'\]"),
    }
    for name, (bad, match) in variants.items():
        with pytest.raises(ValueError, match=match):
            load_graft(save_run(tmp_path / name, g, MINI, graft_cfg=bad))
    ungrafted = edit_meta(save_run(tmp_path / "ungrafted", g, MINI), host_config={"graft": None})
    with pytest.raises(ValueError, match=r"meta\['host_config'\]\['graft'\] is None, expected the graft"):
        load_graft(ungrafted)
    with pytest.raises(ValueError, match="run_dir: expected a training run holding checkpoints/"):
        load_graft(tmp_path / "nothing")
    # Meta edited to drop the frame (not an array: no checksum covers it) is refused by name.
    with pytest.raises(ValueError, match=r"frame params missing"):
        load_graft(edit_meta(str(tmp_path / "ok"), frame=None))


def edit_meta(run_dir: str, **changes) -> str:
    """Rewrite fields of the JSON meta of a run's step 0 in place (orbax's meta/metadata file)."""
    path = os.path.join(run_dir, "checkpoints", "0", "meta", "metadata")
    with open(path) as f:
        meta = json.load(f)
    with open(path, "w") as f:
        json.dump(meta | changes, f)
    return run_dir
