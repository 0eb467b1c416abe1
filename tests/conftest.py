"""Shared pytest set-up: CPU JAX, a deterministic hypothesis profile, the no_pickle fixture."""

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
