"""graft_jax.invariant and graft_jax.checkpoint: the checker's numbers, its CLI on fresh params and on
checkpoints (strict passes, paper drift is reported, a biased graft under the strict criterion exits 1),
and strict checkpoint loading."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from graft_jax.checkpoint import load_graft, save_graft
from graft_jax.config import preset
from graft_jax.geometry import FrameParams
from graft_jax.invariant import check_invariant, main, random_graft

MINI = preset("mini")
FRAME = FrameParams(
    centre=jnp.array([-0.0222, 0.0967, 0.7403]),
    scale=jnp.array(0.5198),
    hand_centres=jnp.zeros((2, 3)),
    hand_scales=jnp.full((2,), 0.2),
)


def test_check_invariant_numbers_on_random_strict_weights():
    report = check_invariant(random_graft(MINI, 0), MINI, jax.random.key(0), batch=3, tokens=4)
    assert report.criterion == "strict" and report.passed and len(report.blocks) == MINI.num_blocks
    for b in report.blocks:
        assert b.max_abs_zero == 0.0 and b.bitwise_zero and b.min_norm_nonzero > 1e-3
    assert report.drift == 0.0


def test_check_invariant_accepts_a_state_and_fails_on_biases():
    cfg = dataclasses.replace(MINI, mode="paper")
    state = nnx.state(random_graft(cfg, 1))  # random (nonzero) biases on the bank-dependent paths
    strict = check_invariant(state, cfg, jax.random.key(0), criterion="strict")
    paper = check_invariant(state, cfg, jax.random.key(0))
    assert not strict.passed and paper.passed  # paper mode reports drift, it does not fail
    assert all(b.max_abs_zero > 1e-3 and not b.bitwise_zero for b in strict.blocks)
    assert paper.drift == strict.drift > 1e-3


@pytest.mark.parametrize("mode", ["strict", "paper"])
def test_cli_fresh_params(mode, capsys):
    """Fresh (initialised) params: both modes give Delta == 0 with zero banks (paper biases init at 0)."""
    assert main(["--preset", "mini", "--mode", mode, "--tokens", "4"]) == 0
    out = capsys.readouterr().out
    assert f"criterion {mode}: PASS (max drift with zero banks 0.000e+00)" in out
    assert out.count(" ok") == MINI.num_blocks


def test_cli_checkpoints_strict_paper_and_broken(tmp_path, capsys):
    strict_dir, paper_dir = tmp_path / "strict", tmp_path / "paper"
    save_graft(strict_dir, random_graft(MINI, 2), MINI, FRAME)
    paper_cfg = dataclasses.replace(MINI, mode="paper")
    save_graft(paper_dir, random_graft(paper_cfg, 3), paper_cfg, FRAME)  # nonzero biases

    assert main(["--checkpoint", str(strict_dir)]) == 0
    assert "criterion strict: PASS" in capsys.readouterr().out
    assert main(["--checkpoint", str(paper_dir)]) == 0  # drift reported, exit 0
    out = capsys.readouterr().out
    drift = float(out.split("max drift with zero banks ")[1].split(")")[0])
    assert "criterion paper: PASS" in out and out.count(" drift\n") == MINI.num_blocks and drift > 1e-3
    assert main(["--checkpoint", str(paper_dir), "--mode", "strict"]) == 1  # a violation is reachable
    assert "VIOLATION" in capsys.readouterr().out


def test_checkpoint_roundtrip_and_strict_loading(tmp_path):
    g = random_graft(MINI, 4)
    path = save_graft(tmp_path / "ok", g, MINI, FRAME)
    g2, cfg2, frame2 = load_graft(path)
    assert cfg2 == MINI
    np.testing.assert_array_equal(np.asarray(frame2.centre), np.asarray(FRAME.centre))
    for a, b in zip(jax.tree.leaves(nnx.state(g)), jax.tree.leaves(nnx.state(g2)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="already holds a checkpoint"):
        save_graft(path, g, MINI, FRAME)

    def variant(name, cfg_json=None, drop=None):
        d = tmp_path / name
        save_graft(d, g, MINI, FRAME)
        if cfg_json is not None:
            (d / "config.json").write_text(json.dumps(cfg_json))
        if drop:
            (d / drop).unlink()
        return d

    three = json.loads((path / "config.json").read_text()) | {"num_blocks": 3}
    one = json.loads((path / "config.json").read_text()) | {"num_blocks": 1}
    bad_field = json.loads((path / "config.json").read_text()) | {"spatial_no_bias": True}
    with pytest.raises(ValueError, match=r"missing parameter\(s\) \['blocks\.2\."):
        load_graft(variant("more_blocks", three))
    with pytest.raises(ValueError, match=r"unexpected parameter\(s\) \['blocks\.1\."):
        load_graft(variant("fewer_blocks", one))
    with pytest.raises(ValueError, match=r"missing frame params \(frame\.json\)"):
        load_graft(variant("no_frame", drop="frame.json"))
    with pytest.raises(ValueError, match=r"GraftConfig: unknown config fields \['spatial_no_bias'\]"):
        load_graft(variant("bad_field", bad_field))
