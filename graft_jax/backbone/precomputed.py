"""PrecomputedTaps: taps (and optionally depth) of an external backbone (DA3, VGGT), read from disk.

Real reconstruction models cannot run in this project; their features are computed elsewhere and
saved per (episode, step) with this schema (version 1), as .npz or .safetensors:

  arrays (N rows = one observation each, V views in openpi order, P = gh * gw cells, row-major)
    tap_<layer>   [N, V, P, c_l]   one per layer id; all the same dtype (float16 | float32 | bfloat16;
                                   in .npz bfloat16 is stored as its uint16 bit pattern)
    episode       [N] int32        episode index of each row
    step          [N] int32        step index within its episode; (episode, step) is unique
    depth         [N, V, gh, gw]   optional float32, metric depth in metres (<= 0 or non-finite = invalid)
  metadata (npz: 0-d/1-d arrays of these names; safetensors: the header's string metadata, JSON)
    schema_version 1; layer_ids [L] ints; grid_hw [2] ints; view_names [V] strings
    (graft_jax.contract.VIEW_NAMES); dtype (string, as above); source (free text)

The reader validates everything at open, against what the caller expects, with ValueErrors that
name the field. It exposes the Backbone attributes (tap_layers, tap_channels, grid_hw); taps come by
(episode, step) rather than from images. Must not import hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

import json
from pathlib import Path

import ml_dtypes
import numpy as np

from graft_jax.contract import VIEW_NAMES

DTYPES = {"float16": np.float16, "float32": np.float32, "bfloat16": ml_dtypes.bfloat16}
SCHEMA_VERSION = 1


def save_precomputed(
    path: str | Path, taps: dict[int, np.ndarray], episode, step, *, grid_hw: tuple[int, int],
    view_names: tuple[str, ...] = VIEW_NAMES, depth: np.ndarray | None = None, source: str = "",
) -> Path:
    """Write taps in schema version 1 (.npz, or .safetensors by suffix). Arrays keep their dtype."""
    path = Path(path)
    layer_ids = sorted(taps)
    dtypes = {np.asarray(taps[k]).dtype for k in layer_ids}
    if len(dtypes) != 1:
        raise ValueError(f"taps: all layers must share one dtype, got {sorted(map(str, dtypes))}")
    dtype = str(dtypes.pop())
    arrays = {f"tap_{k}": np.asarray(taps[k]) for k in layer_ids}
    if dtype == "bfloat16" and path.suffix == ".npz":
        arrays = {k: v.view(np.uint16) for k, v in arrays.items()}  # npz has no bfloat16
    arrays["episode"] = np.asarray(episode, np.int32)
    arrays["step"] = np.asarray(step, np.int32)
    if depth is not None:
        arrays["depth"] = np.asarray(depth, np.float32)
    meta = {"schema_version": SCHEMA_VERSION, "layer_ids": layer_ids, "grid_hw": list(grid_hw),
            "view_names": list(view_names), "dtype": dtype, "source": source}
    if path.suffix == ".safetensors":
        from safetensors.numpy import save_file  # lazy: optional dependency

        save_file(arrays, str(path), metadata={k: json.dumps(v) for k, v in meta.items()})
    elif path.suffix == ".npz":
        np.savez(path, **arrays, **{k: np.asarray(v) for k, v in meta.items()})
    else:
        raise ValueError(f"path: expected a .npz or .safetensors file, got {path.name!r}")
    return path


class PrecomputedTaps:
    """Taps of an external backbone, keyed by (episode, step); validated at open."""

    def __init__(
        self, path: str | Path, *, grid_hw: tuple[int, int] = (18, 24),
        view_names: tuple[str, ...] = VIEW_NAMES, tap_layers: tuple[int, ...] | None = None,
    ):
        """grid_hw and view_names are what the caller expects; tap_layers, if given, must all exist."""
        self.path = Path(path)
        arrays, meta = _read(self.path)
        if int(meta.get("schema_version", -1)) != SCHEMA_VERSION:
            raise ValueError(f"{self.path.name}: schema_version must be {SCHEMA_VERSION}, got "
                             f"{meta.get('schema_version')}")
        for key in ("layer_ids", "grid_hw", "view_names", "dtype"):
            if key not in meta:
                raise ValueError(f"{self.path.name}: missing metadata field {key!r}")
        file_grid = tuple(int(g) for g in meta["grid_hw"])
        if file_grid != tuple(grid_hw):
            raise ValueError(f"{self.path.name}: grid_hw expected {tuple(grid_hw)}, file has {file_grid}")
        names = tuple(str(n) for n in meta["view_names"])
        if len(names) != len(view_names):
            raise ValueError(f"{self.path.name}: expected {len(view_names)} views {view_names}, "
                             f"file has {len(names)} {names}")
        if names != tuple(view_names):
            raise ValueError(f"{self.path.name}: view order expected {tuple(view_names)}, file has {names}")
        dtype = str(meta["dtype"])
        if dtype not in DTYPES:
            raise ValueError(f"{self.path.name}: dtype expected one of {sorted(DTYPES)}, got {dtype!r}")
        layers = tuple(int(k) for k in meta["layer_ids"])
        wanted = tuple(tap_layers) if tap_layers is not None else layers
        missing = [k for k in wanted if k not in layers or f"tap_{k}" not in arrays]
        if missing:
            raise ValueError(f"{self.path.name}: missing tap layer(s) {missing}; file has layer_ids {layers} "
                             f"and arrays {sorted(k for k in arrays if k.startswith('tap_'))}")
        for key in ("episode", "step"):
            if key not in arrays or arrays[key].ndim != 1 or not np.issubdtype(arrays[key].dtype, np.integer):
                raise ValueError(f"{self.path.name}: {key!r} must be a 1-d integer array")
        n = arrays["episode"].shape[0]
        if arrays["step"].shape[0] != n:
            raise ValueError(f"{self.path.name}: 'step' has {len(arrays['step'])} rows, 'episode' has {n}")
        p = file_grid[0] * file_grid[1]
        self._taps = []
        for k in wanted:
            a = arrays[f"tap_{k}"]
            self._taps.append(_as_dtype(a, dtype, f"{self.path.name}: tap_{k}"))
            if a.ndim != 4 or a.shape[:3] != (n, len(names), p):
                raise ValueError(f"{self.path.name}: tap_{k} expected shape [N={n}, V={len(names)}, "
                                 f"P={p}, c], got {list(a.shape)}")
        self._depth = None
        if "depth" in arrays:
            d = arrays["depth"]
            if d.shape != (n, len(names), *file_grid) or not np.issubdtype(d.dtype, np.floating):
                raise ValueError(f"{self.path.name}: depth expected float [N={n}, V={len(names)}, "
                                 f"{file_grid[0]}, {file_grid[1]}], got {d.dtype} {list(d.shape)}")
            self._depth = d.astype(np.float32)
        pairs = zip(arrays["episode"].tolist(), arrays["step"].tolist(), strict=True)
        self._rows = {pair: i for i, pair in enumerate(pairs)}
        if len(self._rows) != n:
            raise ValueError(f"{self.path.name}: (episode, step) pairs must be unique")
        self.episode, self.step = arrays["episode"], arrays["step"]
        self.tap_layers = wanted
        self.tap_channels = tuple(t.shape[-1] for t in self._taps)
        self.grid_hw = file_grid
        self.view_names = names
        self.dtype = dtype
        self.source = str(meta.get("source", ""))

    def __len__(self) -> int:
        return len(self._rows)

    @property
    def has_depth(self) -> bool:
        return self._depth is not None

    def rows(self, episode, step) -> np.ndarray:
        """Row index of each (episode, step); a pair that is not in the file is a ValueError."""
        ep, st = np.broadcast_arrays(np.asarray(episode).ravel(), np.asarray(step).ravel())
        try:
            return np.array([self._rows[(int(e), int(s))] for e, s in zip(ep, st, strict=True)], np.int64)
        except KeyError as err:
            raise ValueError(f"{self.path.name}: no taps for (episode, step) = {err.args[0]}") from None

    def taps(self, episode, step) -> tuple[np.ndarray, ...]:
        """Taps [n, V, P, c_l] of the given observations, in the file's dtype."""
        r = self.rows(episode, step)
        return tuple(t[r] for t in self._taps)

    def depth(self, episode, step) -> np.ndarray:
        """Depth [n, V, gh, gw] in metres, if the file has it."""
        if self._depth is None:
            raise ValueError(f"{self.path.name}: file has no depth; use the measured depth")
        return self._depth[self.rows(episode, step)]


def _read(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    if not path.is_file():
        raise ValueError(f"path: no such file {path}")
    if path.suffix == ".safetensors":
        try:
            from safetensors import safe_open
        except ImportError as err:
            raise ValueError(f"{path.name}: reading .safetensors needs the safetensors package") from err
        with safe_open(str(path), framework="numpy") as f:
            meta = {k: json.loads(v) for k, v in (f.metadata() or {}).items()}
            arrays = {k: f.get_tensor(k) for k in f.keys()}
        return arrays, meta
    if path.suffix == ".npz":
        meta_keys = ("schema_version", "layer_ids", "grid_hw", "view_names", "dtype", "source")
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = {k: arrays.pop(k).tolist() for k in meta_keys if k in arrays}
        return arrays, meta
    raise ValueError(f"path: expected a .npz or .safetensors file, got {path.name!r}")


def _as_dtype(a: np.ndarray, dtype: str, name: str) -> np.ndarray:
    if dtype == "bfloat16" and a.dtype == np.uint16:
        return a.view(ml_dtypes.bfloat16)  # the npz encoding of bfloat16
    if a.dtype != np.dtype(DTYPES[dtype]):
        raise ValueError(f"{name}: dtype expected {dtype} (declared in the file), got {a.dtype}")
    return a
