"""benchmarks.tasks.gym_env: registration, check_env, declared observation shapes, vector env autoreset."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from benchmarks.sim import world as W
from benchmarks.tasks import TASKS, gym_env

CAMEL = ("TouchTop", "PlaceRelative", "StackOn", "RankBySize", "Handover")
gym_env.register_all()


def test_all_ids_registered():
    ids = {f"SpatialGraft/{c}{s}-v0" for c in CAMEL for s in ("", "Randomized")}
    assert ids <= set(gym.registry) and len(ids) == 2 * len(TASKS)
    gym_env.register_all()  # idempotent
    assert sum(k.startswith("SpatialGraft/") for k in gym.registry) == 2 * len(TASKS)


@pytest.fixture(scope="module")
def image_env():
    return gym.make("SpatialGraft/TouchTop-v0").unwrapped


def test_check_env_with_images(image_env):
    check_env(image_env, skip_render_check=True)


def test_observation_shapes_and_values(image_env):
    env = image_env
    obs, info = env.reset(seed=3)
    space = env.observation_space
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert space.contains(obs)
        assert obs["rgb"].shape == (3, 72, 96, 3) and obs["rgb"].dtype == np.uint8
        assert obs["depth_mm"].shape == (3, 72, 96) and obs["depth_mm"].dtype == np.uint16
        for k in ("K", "T_cam_to_world", "state"):
            assert np.all(np.isfinite(obs[k]))
        R = obs["T_cam_to_world"][:, :3, :3].astype(np.float64)
        np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-5)
        # the clean table (0.95 m below the overhead camera) fills the whole overhead view
        d = obs["depth_mm"][0]
        assert np.all((d > 0) & (d <= 951)) and np.median(d) == pytest.approx(950, abs=1)
        assert obs["instruction"] == TASKS["touch_top"].instruction and obs["task_id"] == 0
    np.testing.assert_allclose(obs["T_cam_to_world"][0, :3, 3], [0.0, 0.0, 0.95], atol=1e-6)


@pytest.mark.slow
def test_check_env_randomized_state_only():
    env = gym.make("SpatialGraft/TouchTopRandomized-v0", images=False).unwrapped
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"K", "T_cam_to_world", "state", "instruction", "task_id"}
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(7, np.float32))


@pytest.mark.slow
def test_vector_env_steps_and_autoresets():
    venv = gym.make_vec("SpatialGraft/TouchTop-v0", num_envs=2, vectorization_mode="vector_entry_point",
                        images=False)
    assert isinstance(venv, gym_env.SpatialGraftVectorEnv)
    obs, _ = venv.reset(seed=1)
    assert obs["state"].shape == (2, 8) and obs["K"].shape == (2, 3, 3, 3)
    home = np.concatenate([W.HOME[0], [0.0], W.HOME[1], [0.0]])
    np.testing.assert_allclose(obs["state"], np.broadcast_to(home, (2, 8)), atol=1e-6)
    hold = np.broadcast_to(home, (2, 8)).astype(np.float32)
    ends = []
    for _ in range(TASKS["touch_top"].episode_steps + 1):
        obs, reward, term, trunc, _ = venv.step(hold)
        ends.append(term | trunc)
        assert np.all(np.isfinite(obs["state"]))
    ends = np.array(ends)
    assert np.all(ends[49]) and not np.any(ends[:49]) and not np.any(ends[50])  # truncated at step 50
    np.testing.assert_allclose(obs["state"], np.broadcast_to(home, (2, 8)), atol=1e-6)  # the reset step


@pytest.mark.slow
@pytest.mark.parametrize("env_id", [f"SpatialGraft/{c}{s}-v0" for c in CAMEL for s in ("", "Randomized")])
def test_every_env_jits_steps_keeps_shapes_no_nan(env_id):
    env = gym.make(env_id).unwrapped
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    for _ in range(3):
        obs, *_ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        assert all(np.all(np.isfinite(obs[k])) for k in ("K", "T_cam_to_world", "state"))
        assert np.mean(obs["depth_mm"][0] > 0) > 0.99  # the table fills the overhead view
