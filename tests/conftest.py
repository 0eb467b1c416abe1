"""Shared pytest set-up: CPU JAX, a deterministic hypothesis profile, the no_pickle fixture, and the tiny
trained checkpoints of test_evaluate and test_serve."""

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
    """(tmp, base, graft): a tiny trained base and a graft on it (2 steps each), shared by test_evaluate
    and test_serve (one session fixture: each would otherwise train its own)."""
    from benchmarks import train as T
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
            graft_warmup_steps=1,
        ),
        frames,
    )
    assert graft["invariant"]["passed"] and graft["invariant"]["drift"] == 0.0
    return tmp, base, graft
