"""Save and strictly load a graft: orbax parameters, config JSON and frame parameters in one directory.

Layout of DIR: params/ (orbax PyTree, a flat dict keyed "blocks.0.primary.w_q"), config.json (GraftConfig),
frame.json (FrameParams: the frame the graft reasons in; loading a graft without it is an error, see
docs/architecture.md).
Loading is strict: a missing or extra parameter, a shape mismatch, an unknown config field or a missing
frame file is a ValueError naming it (paper "Architectural verification": strict checkpoint loading).
Must not import hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

import json
import pathlib

import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from graft_jax.config import GraftConfig, config_from_dict, config_to_dict
from graft_jax.geometry import FrameParams
from graft_jax.graft import Graft


def save_graft(directory, graft: Graft, cfg: GraftConfig, frame: FrameParams) -> pathlib.Path:
    """Write DIR/params (orbax), DIR/config.json and DIR/frame.json; DIR must not hold a checkpoint yet."""
    path = pathlib.Path(directory).absolute()
    if (path / "params").exists():
        raise ValueError(f"directory: {path} already holds a checkpoint (params/)")
    path.mkdir(parents=True, exist_ok=True)
    flat = {k: np.asarray(v) for k, v in _flatten(nnx.state(graft, nnx.Param).to_pure_dict()).items()}
    ckpt = ocp.PyTreeCheckpointer()
    ckpt.save(path / "params", flat)
    (path / "config.json").write_text(json.dumps(config_to_dict(cfg), indent=2))
    (path / "frame.json").write_text(frame.to_json())
    return path


def load_graft(directory, *, dtype=jnp.float32) -> tuple[Graft, GraftConfig, FrameParams]:
    """(graft, cfg, frame) from DIR; every parameter of Graft(cfg) present with its shape, none extra."""
    path = pathlib.Path(directory).absolute()
    for name in ("params", "config.json", "frame.json"):
        if not (path / name).exists():
            what = "frame params" if name == "frame.json" else name
            raise ValueError(f"checkpoint {path}: missing {what} ({name})")
    cfg = config_from_dict(GraftConfig, json.loads((path / "config.json").read_text()))
    frame = FrameParams.from_json((path / "frame.json").read_text())
    saved = ocp.PyTreeCheckpointer().restore(path / "params")
    abstract = nnx.eval_shape(lambda: Graft(cfg, rngs=nnx.Rngs(0), dtype=dtype))
    graphdef, state = nnx.split(abstract)
    want = _flatten(nnx.state(abstract, nnx.Param).to_pure_dict())
    missing, extra = sorted(set(want) - set(saved)), sorted(set(saved) - set(want))
    if missing:
        raise ValueError(f"checkpoint {path}: missing parameter(s) {missing}")
    if extra:
        raise ValueError(f"checkpoint {path}: unexpected parameter(s) {extra}")
    for k, spec in want.items():
        if tuple(saved[k].shape) != tuple(spec.shape):
            raise ValueError(
                f"checkpoint {path}: parameter {k} has shape {tuple(saved[k].shape)}, "
                f"expected {tuple(spec.shape)}"
            )
    pure = state.to_pure_dict()
    _assign(pure, {k: jnp.asarray(saved[k], want[k].dtype) for k in want})
    nnx.replace_by_pure_dict(state, pure)
    return nnx.merge(graphdef, state), cfg, frame


def _flatten(tree, prefix: str = "") -> dict:
    out = {}
    for k, v in tree.items():
        key = f"{prefix}{k}"
        out.update(_flatten(v, key + ".") if isinstance(v, dict) else {key: v})
    return out


def _assign(tree, flat: dict, prefix: str = "") -> None:
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            _assign(v, flat, key + ".")
        else:
            tree[k] = flat[key]
