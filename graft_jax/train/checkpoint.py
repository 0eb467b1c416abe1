"""The one checkpoint format: orbax steps of a TrainState and its JSON metadata, loaded strictly, verified.

    python -m graft_jax.invariant --checkpoint RUN_DIR [--step N]   # the graft of a run, via load_graft

A checkpoint step holds `state` (params of every group, optimizer states, step, base RNG) and
`meta` (the config, frame params, action/state normalisation stats, the data iterator position, and
`checksums`: the sha256 of every saved array's bytes, keyed by its path, e.g. "params/host/w").
Loading compares the saved parameter paths and shapes with what the caller's model expects and
names every missing or extra parameter, refuses a checkpoint without frame params (the graft's frame
is fitted on the training split; a graft without it is meaningless), and checks every restored array
against its checksum: a changed byte, a truncated or missing array file, or the meta of another
checkpoint is a ValueError naming the checkpoint and the entry. A checkpoint written before checksums
(no `checksums` in meta) loads unverified. A refused read leaves nothing running: orbax runs a restore
in an event loop that it closes as soon as the first array fails, abandoning the reads still in flight
(tensorstore's callbacks into the closed loop then print `RuntimeError: Event loop is closed`, and the
reads collected at exit `Exception ignored in <coroutine ...>`, after the refusal); here every read's
loop finishes its tasks before it closes (`_finishing_reads`), so a refusal is the last thing a CLI
prints. Nothing on these paths unpickles (orbax: tensorstore + JSON).
A bare graft is read from a run by `load_graft` (its config from meta["host_config"]["graft"]).
Imports nothing of hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import os
import re
import threading
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from graft_jax.config import GraftConfig, config_from_dict
from graft_jax.geometry import FrameParams
from graft_jax.graft import Graft
from graft_jax.nnx_utils import on_this_device, this_device
from graft_jax.train.state import TrainState

REQUIRED_META = ("config", "frame", "norm_stats", "data_position")
CHECKSUMS = "checksums"  # meta key: {array path: sha256 hex of its C-order bytes}, written by save
FINISH_PENDING_S = 600.0  # how long a closing restore loop waits for its abandoned reads (then cancels)


def fingerprint(meta: Mapping[str, Any]) -> str:
    """The one checkpoint fingerprint: sha256 of a saved step's array checksums (its meta, canonical JSON),
    which weights a result was computed from (a retrained run at the same step has another), without
    reading the arrays. Evaluation's partial files, kept evaluations and diagnostics all store this."""
    return hashlib.sha256(json.dumps(meta.get(CHECKSUMS), sort_keys=True).encode()).hexdigest()


class CheckpointManager:
    """Thin orbax CheckpointManager: `save(state, meta)`, `restore(target)`, `latest_step()`; `close()`
    (or `with CheckpointManager(d) as ckpt:`) waits for orbax's outstanding work and closes it."""

    def __init__(self, directory: str | os.PathLike, *, max_to_keep: int | None = 2):
        self.directory = os.path.abspath(os.fspath(directory))
        # Handlers named up front: a fresh manager (another process) can then read item metadata.
        self._mngr = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
            item_handlers={"state": ocp.StandardCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()},
        )

    def __enter__(self) -> CheckpointManager:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Wait for outstanding saves and close orbax's manager (its threads and metadata stores)."""
        self._mngr.close()

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._mngr.all_steps())

    def save(self, state: TrainState, meta: Mapping[str, Any]) -> int:
        """Blocking save at state.step; meta must carry REQUIRED_META (JSON-serialisable). The array
        checksums are computed here and stored in meta (any `checksums` the caller passes are replaced)."""
        _check_meta(dict(meta), f"save to {self.directory}")
        step = int(jax.device_get(state.step))
        tree = state.to_dict()
        meta = {**meta, CHECKSUMS: array_checksums(tree)}
        self._mngr.save(
            step, args=ocp.args.Composite(state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta)),
            force=True,
        )
        self._mngr.wait_until_finished()
        return step

    def read_meta(self, step: int | None = None) -> dict[str, Any]:
        step = self._resolve(step)
        meta = self._read(step, "metadata", meta=ocp.args.JsonRestore())["meta"]
        _check_meta(meta, self._where(step))
        return meta

    def saved_tree(self, step: int | None = None) -> Any:
        """The saved state's tree of orbax ArrayMetadata (shape, dtype); no array is read."""
        step = self._resolve(step)
        try:
            with _finishing_reads():
                saved = self._mngr.item_metadata(step)["state"]
        except Exception as err:  # noqa: BLE001 (orbax and tensorstore raise bare Exception)
            raise _unreadable(self._where(step), "array metadata", err) from err
        return getattr(saved, "tree", saved)  # orbax TreeMetadata (0.12) or the bare tree

    def restore(self, target: TrainState, step: int | None = None) -> tuple[TrainState, dict[str, Any]]:
        """Strict, verified restore into the structure (and shardings) of `target` (arrays or
        ShapeDtypeStructs); arrays are read in their saved dtype (what the checksums are of), then cast."""
        step = self._resolve(step)
        meta = self.read_meta(step)
        where = self._where(step)
        saved = self.saved_tree(step)
        check_params_match(saved["params"], target.params, where)
        saved_dtype = {k: x.dtype for k, x in _flat_paths(saved)}
        flat, treedef = jax.tree_util.tree_flatten_with_path(target.to_dict())
        abstract = [_abstract(x, saved_dtype.get(_path_str(p))) for p, x in flat]
        restored = self._read(
            step, "arrays", state=ocp.args.StandardRestore(jax.tree_util.tree_unflatten(treedef, abstract))
        )["state"]
        verify_checksums(restored, meta, where)
        cast = [x if x.dtype == t.dtype else x.astype(t.dtype) for x, t in
                zip(jax.tree.leaves(restored), (x for _, x in flat), strict=True)]
        return TrainState.from_dict(jax.tree_util.tree_unflatten(treedef, cast)), meta

    def restore_groups(
        self, groups: Sequence[str], target_params: Mapping[str, Any], step: int | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Only some parameter groups (e.g. the base's "host" to start a graft), strictly per group."""
        step = self._resolve(step)
        meta = self.read_meta(step)
        where = self._where(step)
        saved = self.saved_tree(step)
        saved_groups = saved["params"] or {}
        wanted = {g: target_params[g] for g in groups}
        # An absent group is an empty one (orbax drops empty subtrees): its parameters are named missing.
        check_params_match({g: saved_groups.get(g) or {} for g in groups}, wanted, where)
        # Restore the whole saved state as saved, verify it, then keep the wanted groups (orbax needs
        # the full structure; the unwanted groups are small next to a training run).
        full = self._read(step, "arrays", state=ocp.args.StandardRestore(on_this_device(saved)))["state"]
        verify_checksums(full, meta, where)
        out = {}
        for g in groups:
            flat_t, treedef = jax.tree_util.tree_flatten_with_path(wanted[g])
            saved_flat = dict(_flat_paths((full["params"] or {}).get(g) or {}))
            leaves = [np.asarray(saved_flat[_path_str(p)]).astype(np.dtype(x.dtype)) for p, x in flat_t]
            out[g] = jax.tree_util.tree_unflatten(treedef, leaves)
        return out, meta

    def _read(self, step: int, what: str, **items) -> Any:
        """orbax restore of some items; a missing, truncated or undecodable file is a ValueError, raised
        once every read of the restore has ended (none is left running to print after it)."""
        try:
            with _finishing_reads():
                return self._mngr.restore(step, args=ocp.args.Composite(**items))
        except Exception as err:  # noqa: BLE001 (tensorstore raises bare Exception on a bad file)
            raise _unreadable(self._where(step), what, err) from err

    def _where(self, step: int) -> str:
        return f"checkpoint {self.directory} step {step}"

    def _resolve(self, step: int | None) -> int:
        steps = self.all_steps()
        if not steps:
            raise FileNotFoundError(f"checkpoint directory {self.directory}: no checkpoint steps found")
        if step is None:
            return max(steps)
        if step not in steps:
            raise ValueError(f"checkpoint {self.directory}: step {step} not found (steps: {steps})")
        return step


def array_checksums(tree: Any) -> dict[str, str]:
    """{path: sha256 hex of the array's C-order bytes} of every array leaf (device arrays are fetched)."""
    host = jax.device_get(tree)
    return {k: hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest() for k, x in _flat_paths(host)}


def verify_checksums(restored: Any, meta: Mapping[str, Any], where: str) -> None:
    """ValueError naming every restored array whose checksum differs from meta's, or that one lacks."""
    want = meta.get(CHECKSUMS)
    if want is None:
        return  # written before checksums were stored: nothing to verify against
    got = array_checksums(restored)
    changed = sorted(k for k in set(want) & set(got) if want[k] != got[k])
    unlisted, unread = sorted(set(got) - set(want)), sorted(set(want) - set(got))
    parts = [f"{what} ({len(ks)}): {', '.join(ks)}" for what, ks in
             (("checksum mismatch", changed), ("not in meta's checksums", unlisted),
              ("in meta's checksums but not restored", unread)) if ks]
    if parts:
        raise ValueError(f"{where}: integrity check failed: " + " | ".join(parts) + " (the array files "
                         "changed after saving, or the metadata is another checkpoint's)")


def load_graft(run_dir: str | os.PathLike, step: int | None = None) -> tuple[Graft, GraftConfig, FrameParams]:
    """The graft of a training run (RUN_DIR/checkpoints, e.g. of benchmarks.run.train), strictly and verified.

    Config: meta["host_config"]["graft"]. Weights: the "graft" parameter group, which holds the host's
    Graft under one key (hosts.pi05: its `graft` attribute). Dtypes: the parameters stay in their saved
    dtype; the graft computes in the narrower of that and the run's meta["config"]["dtype"] (the
    trainer's compute dtype; float32 when absent), so a bfloat16 run is checked in bfloat16.
    """
    directory = os.path.join(os.path.abspath(os.fspath(run_dir)), "checkpoints")
    if not os.path.isdir(directory):
        raise ValueError(f"run_dir: expected a training run holding checkpoints/, got {run_dir}")
    with CheckpointManager(directory) as ckpt:
        return _load_graft(ckpt, step)


def _load_graft(ckpt: CheckpointManager, step: int | None) -> tuple[Graft, GraftConfig, FrameParams]:
    step = ckpt._resolve(step)
    where = ckpt._where(step)
    meta = ckpt.read_meta(step)
    graft_dict = (meta.get("host_config") or {}).get("graft")
    if not isinstance(graft_dict, Mapping):
        raise ValueError(f"{where}: meta['host_config']['graft'] is {graft_dict!r}, expected the graft "
                         "config of a grafted run")
    cfg = config_from_dict(GraftConfig, graft_dict)
    saved = (ckpt.saved_tree(step)["params"] or {}).get("graft") or {}
    if len(saved) != 1:
        raise ValueError(f"{where}: the 'graft' parameter group holds {sorted(saved)}, expected one key "
                         "(the host's Graft)")
    (key,) = saved
    dtypes = sorted({np.dtype(x.dtype).name for _, x in _flat_paths(saved)})
    if len(dtypes) != 1:
        raise ValueError(f"{where}: graft parameters in {dtypes}, expected one dtype")
    param_dtype = jnp.dtype(dtypes[0])
    run_dtype = jnp.dtype(meta["config"].get("dtype") or "float32")
    dtype = min(param_dtype, run_dtype, key=lambda d: d.itemsize)
    abstract = nnx.eval_shape(lambda: Graft(cfg, rngs=nnx.Rngs(0), dtype=dtype, param_dtype=param_dtype))
    graphdef, state = nnx.split(abstract)
    params, _ = ckpt.restore_groups(["graft"], {"graft": {key: state}}, step)
    graft = nnx.merge(graphdef, jax.tree.map(jnp.asarray, params["graft"][key]))
    return graft, cfg, FrameParams.from_json(_json_frame(meta["frame"]))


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


def _unreadable(where: str, what: str, err: BaseException) -> ValueError:
    """A ValueError for an orbax read that failed, naming the entry when tensorstore's message does."""
    text = f"{err} {err.__cause__ or ''}"
    names = re.findall(r'reading "([^"/]+)/', text) or re.findall(r"'path': '([^'/]+)/'", text)
    entry = f" (entry {names[0].replace('.', '/')})" if names else ""
    first = (str(err.__cause__ or err).splitlines() or [type(err).__name__])[0][:300]
    return ValueError(f"{where}: cannot read its {what}{entry}: a file is missing, truncated or corrupt "
                      f"({first})")


class _FinishingPolicy(asyncio.DefaultEventLoopPolicy):
    """asyncio's default policy, whose loops finish (or, after FINISH_PENDING_S, cancel) their pending
    tasks before they close. orbax runs a restore in a fresh loop (run_until_complete, then close): when
    one array fails, asyncio.gather raises and the sibling reads stay pending in the closed loop, to call
    back into it as tensorstore completes them, or to be collected at interpreter exit."""

    def new_event_loop(self) -> asyncio.AbstractEventLoop:
        loop = super().new_event_loop()
        close = loop.close

        def finish_then_close() -> None:
            if not loop.is_closed() and not loop.is_running():
                _finish_pending(loop)
            close()

        loop.close = finish_then_close
        return loop


def _finish_pending(loop: asyncio.AbstractEventLoop) -> None:
    """Run the loop until its pending tasks end, their exceptions retrieved (they are the failed
    restore's siblings; the first failure is already raised)."""
    for cancel in (False, True):
        pending = [t for t in asyncio.all_tasks(loop) if not t.done()]
        if not pending:
            return
        if cancel:
            for t in pending:
                t.cancel()
        done = loop.run_until_complete(asyncio.wait(pending, timeout=None if cancel else FINISH_PENDING_S))[0]
        for t in done:
            if not t.cancelled():
                t.exception()  # retrieved: no "Task exception was never retrieved" at collection


_FINISHING_LOCK = threading.Lock()
_finishing_depth = 0
_outer_policy: asyncio.AbstractEventLoopPolicy | None = None


@contextlib.contextmanager
def _finishing_reads() -> Iterator[None]:
    """Within: new asyncio loops (orbax's restore loops, in any thread) finish their tasks before closing.
    Reentrant and thread-safe; the previous policy is put back when the outermost exits."""
    global _finishing_depth, _outer_policy
    with _FINISHING_LOCK:
        if _finishing_depth == 0:
            _outer_policy = asyncio.get_event_loop_policy()
            asyncio.set_event_loop_policy(_FinishingPolicy())
        _finishing_depth += 1
    try:
        yield
    finally:
        with _FINISHING_LOCK:
            _finishing_depth -= 1
            if _finishing_depth == 0:
                asyncio.set_event_loop_policy(_outer_policy)
                _outer_policy = None


def _json_frame(frame: Any) -> str:
    return frame if isinstance(frame, str) else json.dumps(frame)


def _abstract(x: Any, dtype: Any = None) -> Any:
    dtype = x.dtype if dtype is None else dtype
    return jax.ShapeDtypeStruct(np.shape(x), dtype, sharding=getattr(x, "sharding", None) or this_device())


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
