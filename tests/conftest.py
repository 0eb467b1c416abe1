"""Shared pytest set-up: CPU JAX, a deterministic hypothesis profile, one XLA compile cache per session, the
no_pickle fixture, the tiny trained checkpoints of test_evaluate, test_serve and test_diagnostics, and the
truncated base run whose refusal the evaluate and serve CLIs must print last."""

import contextlib
import os
import pickle

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

# Compiles dominate example time on 2 CI cores; deadlines would only measure that.
settings.register_profile("ci", deadline=None, derandomize=True, print_blob=True)
settings.load_profile("ci")


@pytest.fixture(scope="session", autouse=True)
def session_compile_cache(tmp_path_factory):
    """The session's one XLA compile cache from the first test on (the directory and floor of
    tests.test_train.use_compile_cache, which the trained fixtures call again): a program that several modules
    compile with the same HLO compiles once. jax alone is imported here, not the benchmarks."""
    import jax

    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.getbasetemp() / "xla_cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture
def no_pickle(monkeypatch):
    """A context in which loading executes no pickled code: pickle's loaders raise and np.load refuses
    allow_pickle=True (and never defaults to it). `with no_pickle(): load(...)`."""

    def refuse(*args, **kwargs):
        raise AssertionError("pickle used while loading")

    real_load = np.load

    def load(*args, allow_pickle=False, **kwargs):
        if allow_pickle:
            raise AssertionError("np.load(allow_pickle=True) while loading")
        return real_load(*args, allow_pickle=False, **kwargs)

    @contextlib.contextmanager
    def forbid():
        with monkeypatch.context() as m:
            for name in ("load", "loads", "Unpickler"):
                m.setattr(pickle, name, refuse)
            m.setattr(np, "load", load)
            yield

    return forbid


@pytest.fixture(scope="session")
def checkpoints(tmp_path_factory):
    """(tmp, base, graft): a tiny trained base and a graft on it (2 steps each, the graft saved at both),
    shared by test_evaluate, test_serve and test_diagnostics (one session fixture: each would otherwise train
    its own). No graft-only warmup (graft.warmup_steps 0): a second stage is a second jitted train step, a
    second compile of the graft's training (test_train's DiT graft_only run, slow, holds the host fixed)."""
    from benchmarks.run import train as T
    from tests.test_train import synth_frames, tiny, tiny_backbone, use_compile_cache

    tmp = tmp_path_factory.mktemp("eval")
    use_compile_cache(tmp_path_factory)
    backbone = tiny_backbone(tmp)
    frames = synth_frames()
    base = T.train(tiny(tmp, "base", steps=2), frames)
    graft = T.train(
        tiny(
            tmp,
            "graft",
            steps=2,
            host="pi05_tiny",
            init_from=base["run_dir"],
            backbone=backbone,
            save_interval=1,  # keep 2: both steps stay (test_diagnostics' delta ratio reads each)
        ),
        frames,
    )
    assert graft["invariant"]["passed"] and graft["invariant"]["drift"] == 0.0
    return tmp, base, graft


@pytest.fixture(scope="session")
def truncated_base_run(tmp_path_factory) -> str:
    """A pi05_tiny_base run (zero weights plus a 32 MiB ballast group, step 0) with every array file emptied:
    load_policy refuses it at the arrays (benchmarks.run.evaluate and benchmarks.run.serve,
    whose refusal must be the last line they print; tests.test_invariant.refused_last)."""
    import json

    import jax
    import jax.numpy as jnp

    from benchmarks import policy
    from graft_jax.config import config_to_dict
    from graft_jax.train import CheckpointManager, TrainState
    from tests.test_invariant import FRAME, ballast, truncate_array_files

    cfg = policy.host_config("pi05_tiny_base")
    _, abstract = policy.abstract_params(cfg)
    host = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), abstract["host"])
    params = {"host": host, "ballast": ballast()}
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state={}, rng=jax.random.PRNGKey(0))
    meta = {"config": {"host": "pi05_tiny_base"}, "host_config": config_to_dict(cfg),
            "frame": json.loads(FRAME.to_json()), "norm_stats": {}, "data_position": 0}
    run = str(tmp_path_factory.mktemp("truncated") / "base")
    CheckpointManager(os.path.join(run, "checkpoints")).save(state, meta)
    # every file: load_policy restores the host's groups, not the ballast, and OCDBT may pack all of the
    # host's arrays into the largest file (make test on 2026-12-25 found them there), which a spared largest
    # file would leave readable
    truncate_array_files(run, spare_largest=False)
    return run
