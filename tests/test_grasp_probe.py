"""benchmarks.analysis.grasp_probe: the expert's close in closed form and its captures against the capture
box, the slope against NumPy.

  pytest tests/test_grasp_probe.py
"""

import numpy as np
import pytest

from benchmarks.analysis import grasp_probe as G
from benchmarks.sim.env import CAPTURE, GRIP_CLOSE, GRIP_RATE
from benchmarks.tasks import base


def test_slope_matches_numpy_polyfit():
    rng = np.random.default_rng(0)
    x = rng.normal(size=20)
    y = 0.7 * x + 0.3 * rng.normal(size=20)
    (slope, _), cov = np.polyfit(x, y, 1, cov=True)
    got = G._slope(x, y)
    assert got["slope"] == pytest.approx(slope, rel=1e-12)
    assert got["se"] == pytest.approx(np.sqrt(cov[0, 0]), rel=1e-10)
    assert got["r2"] == pytest.approx(np.corrcoef(x, y)[0, 1] ** 2, rel=1e-12)


@pytest.mark.slow
def test_expert_closes_on_the_cube_and_captures_exactly_inside_the_capture_box():
    """The expert with its left TCP shifted per episode (not the first): it closes at its planned step, and
    the weld takes iff the cube is within CAPTURE of the TCP then (Clean place_relative: the cube is the one
    graspable object); unshifted, it takes, lifts and places the cube."""
    shift = np.array([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [0.0, 0.03, 0.0], [0.0, 0.04, 0.0]])  # metres
    assert (np.abs(shift) <= np.asarray(CAPTURE)).all(1).tolist() == [True, False, True, False]
    expert = G.expert_chunks("place_relative", "clean")

    def shifted(state, raw, c):
        chunk = np.array(expert(state, raw, c))
        chunk[:, :, :3] += shift[:, None]
        return chunk

    r = G.probe(shifted, "place_relative", "clean", list(range(3_000_000, 3_000_004)), 12)
    # the pick's plan (tasks.base.pick_place): approach, descend, then close; the grip crosses the
    # threshold on the close segment's ceil(GRIP_CLOSE / GRIP_RATE)-th step
    want = base.APPROACH + base.DESCEND + int(np.ceil(GRIP_CLOSE / GRIP_RATE)) - 1
    assert r["close_step"].tolist() == [want] * 4 and r["closed"].all()
    assert r["success"][0] and r["rise"][0] > G.LIFTED_M
    np.testing.assert_allclose(r["cube"] - r["tcp"], -shift, atol=2e-3)  # the TCP had reached its target
    assert r["captured"].tolist() == [True, False, True, False]
    s = G.summarize(r)
    assert s["offset_at_close_cm"]["inside_per_axis"] == pytest.approx([0.75, 0.75, 1.0])


def test_bank_modes_need_a_grafted_checkpoint():
    import types

    with pytest.raises(ValueError, match="needs a grafted checkpoint"):
        G.policy_chunks(types.SimpleNamespace(grafted=False), "place_relative", 2, mode="bank_off")
