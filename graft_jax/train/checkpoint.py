"""orbax checkpoints of a TrainState plus its JSON metadata, loaded strictly.

A checkpoint step holds `state` (params of every group, optimizer states, step, base RNG) and
`meta` (the config, frame params, action/state normalisation stats, the data iterator position).
Loading compares the saved parameter paths and shapes with what the caller's model expects and
names every missing or extra parameter, and refuses a checkpoint without frame params (the
graft's frame is fitted on the training split; a graft without it is meaningless).
Imports nothing of hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from graft_jax.train.state import TrainState

REQUIRED_META = ("config", "frame", "norm_stats", "data_position")


class CheckpointManager:
    """Thin orbax CheckpointManager: `save(state, meta)`, `restore(target)`, `latest_step()`."""

    def __init__(self, directory: str | os.PathLike, *, max_to_keep: int | None = 2):
        self.directory = os.path.abspath(os.fspath(directory))
        # Handlers named up front: a fresh manager (another process) can then read item metadata.
        self._mngr = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
            item_handlers={"state": ocp.StandardCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()},
        )

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._mngr.all_steps())

    def save(self, state: TrainState, meta: Mapping[str, Any]) -> int:
        """Blocking save at state.step; meta must carry REQUIRED_META (JSON-serialisable)."""
        _check_meta(dict(meta), f"save to {self.directory}")
        step = int(jax.device_get(state.step))
        self._mngr.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state.to_dict()), meta=ocp.args.JsonSave(dict(meta))
            ),
            force=True,
        )
        self._mngr.wait_until_finished()
        return step

    def read_meta(self, step: int | None = None) -> dict[str, Any]:
        step = self._resolve(step)
        meta = self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        _check_meta(meta, f"checkpoint {self.directory} step {step}")
        return meta

    def restore(self, target: TrainState, step: int | None = None) -> tuple[TrainState, dict[str, Any]]:
        """Strict restore into the structure (and shardings) of `target` (arrays or ShapeDtypeStructs)."""
        step = self._resolve(step)
        meta = self.read_meta(step)
        check_params_match(
            self._saved_tree(step)["params"], target.params, f"checkpoint {self.directory} step {step}"
        )
        abstract = jax.tree.map(_abstract, target.to_dict())
        restored = self._mngr.restore(
            step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract))
        )["state"]
        return TrainState.from_dict(restored), meta

    def restore_groups(
        self, groups: Sequence[str], target_params: Mapping[str, Any], step: int | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Only some parameter groups (e.g. the base's "host" to start a graft), strictly per group."""
        step = self._resolve(step)
        meta = self.read_meta(step)
        saved_tree = self._saved_tree(step)
        where = f"checkpoint {self.directory} step {step}"
        saved_groups = saved_tree["params"] or {}
        wanted = {g: target_params[g] for g in groups}
        # An absent group is an empty one (orbax drops empty subtrees): its parameters are named missing.
        check_params_match({g: saved_groups.get(g) or {} for g in groups}, wanted, where)
        # Restore the whole saved params tree as numpy, then keep the wanted groups (orbax needs
        # the full structure; the unwanted groups are small next to a training run).
        full = self._mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))["state"]
        out = {}
        for g in groups:
            flat_t, treedef = jax.tree_util.tree_flatten_with_path(wanted[g])
            saved_flat = dict(_flat_paths((full["params"] or {}).get(g) or {}))
            leaves = [np.asarray(saved_flat[_path_str(p)]).astype(np.dtype(x.dtype)) for p, x in flat_t]
            out[g] = jax.tree_util.tree_unflatten(treedef, leaves)
        return out, meta

    def _saved_tree(self, step: int) -> Any:
        saved = self._mngr.item_metadata(step)["state"]
        return getattr(saved, "tree", saved)  # orbax TreeMetadata (0.12) or the bare tree

    def _resolve(self, step: int | None) -> int:
        steps = self.all_steps()
        if not steps:
            raise FileNotFoundError(f"checkpoint directory {self.directory}: no checkpoint steps found")
        if step is None:
            return max(steps)
        if step not in steps:
            raise ValueError(f"checkpoint {self.directory}: step {step} not found (steps: {steps})")
        return step


def check_params_match(saved: Any, expected: Any, where: str) -> None:
    """ValueError naming every missing/extra parameter path and every shape mismatch."""
    s = dict(_flat_paths(saved))
    e = dict(_flat_paths(expected))
    missing = sorted(set(e) - set(s))
    extra = sorted(set(s) - set(e))
    shapes = sorted(
        f"{k}: saved {tuple(s[k].shape)}, expected {tuple(e[k].shape)}"
        for k in set(s) & set(e)
        if tuple(getattr(s[k], "shape", ())) != tuple(getattr(e[k], "shape", ()))
    )
    if missing or extra or shapes:
        parts = []
        if missing:
            parts.append(f"missing parameters ({len(missing)}): {', '.join(missing)}")
        if extra:
            parts.append(f"extra parameters ({len(extra)}): {', '.join(extra)}")
        if shapes:
            parts.append(f"shape mismatches ({len(shapes)}): {'; '.join(shapes)}")
        raise ValueError(f"{where}: strict load failed: " + " | ".join(parts))


def _check_meta(meta: dict[str, Any], where: str) -> None:
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise ValueError(f"{where}: metadata is missing {missing} (required: {list(REQUIRED_META)})")
    if not meta["frame"]:
        raise ValueError(
            f"{where}: frame params missing (meta['frame'] is empty); they are fitted on the training "
            "split before training and must be stored with every checkpoint"
        )


def _abstract(x: Any) -> Any:
    if isinstance(x, jax.ShapeDtypeStruct):
        return x
    return jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=getattr(x, "sharding", None))


def _path_str(path) -> str:
    parts = []
    for k in path:
        for attr in ("key", "idx", "name"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return "/".join(parts)


def _flat_paths(tree: Any) -> list[tuple[str, Any]]:
    flat, _ = jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: x is None)
    return [(_path_str(p), x) for p, x in flat if x is not None]
