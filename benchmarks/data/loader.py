"""Training samples from the demonstration shards of benchmarks.data.collect (format, reader:
benchmarks.data.shards).

A training sample is (observation at step t, action chunk of `horizon` actions from t): actions
t..t+horizon-1 of the same episode; past the episode's end the chunk repeats its last action
(openpi / LeRobot padding) and `action_is_pad` marks those entries. Keys of a sample dict follow the
observation/action contract (benchmarks.policy.to_batch): rgb uint8 [v h w 3],
depth_mm uint16 [v h w] (0 = invalid), K [v 3 3], T_cam_to_world [v 4 4], anchors [2 3], state [8],
actions [horizon 8], action_is_pad [horizon], instruction str, task str, plus episode/step ids.

Every shard is checked whole before any of it is used (benchmarks.data.shards.read_shard).

A dataset directory may also be a LeRobot v2.1 or v3.0 export of the shards (meta/info.json; written and
read back exactly by benchmarks.data.lerobot, which needs pyarrow and opencv): the same samples come out.
NumPy only otherwise (no jax, never hosts or graft_jax models); normalisation statistics reuse
graft_jax.train.normalize.fit_norm_stats.
"""

from __future__ import annotations

import collections
import concurrent.futures
import ctypes
import itertools
import os
from collections.abc import Callable, Iterable, Iterator, Sequence

import numpy as np

from benchmarks.data.shards import FRAME_KEYS, OPTIONAL_FRAME_KEYS, read_meta, read_shard
from graft_jax.train.normalize import fit_norm_stats


def dataset_dirs(root: str, tasks: Sequence[str] | None = None,
                 configs: Sequence[str] | None = None) -> list[str]:
    """Dataset directories: root itself, or root/<task>/<config>, each holding our shards (meta.json) or a
    LeRobot v2.1 or v3.0 export of them (meta/info.json, benchmarks.data.lerobot)."""
    if is_dataset(root):
        return [root]
    tasks = sorted(os.listdir(root)) if tasks is None else list(tasks)
    dirs = []
    for t in tasks:
        for c in (("clean", "randomized") if configs is None else configs):
            d = os.path.join(root, t, c)
            if is_dataset(d):
                dirs.append(d)
            elif tasks is not None and configs is not None:
                raise ValueError(f"root: no dataset (meta.json or meta/info.json) at {d}; run python -m "
                                 f"benchmarks.data.collect --task {t} --config {c} --out {d}")
    if not dirs:
        raise ValueError(f"root: no dataset (meta.json or meta/info.json) under {root!r}")
    return dirs


def is_dataset(directory: str) -> bool:
    return any(os.path.isfile(os.path.join(directory, *p)) for p in (("meta.json",), ("meta", "info.json")))


def read_dataset(directory: str) -> Iterator[dict[str, np.ndarray]]:
    """The shards of one dataset directory, one at a time, each checked whole (read_shard), or those of its
    LeRobot v2.1 or v3.0 export (benchmarks.data.lerobot_format.read_shards: the same arrays, exactly)."""
    if os.path.isfile(os.path.join(directory, "meta.json")):
        for entry in read_meta(directory)["shards"]:
            yield read_shard(directory, entry)
    else:
        from benchmarks.data import lerobot_format  # pyarrow and opencv: only for LeRobot datasets

        yield from lerobot_format.read_shards(directory)


def load_frames(root: str, tasks: Sequence[str] | None = None, configs: Sequence[str] | None = None,
                horizon: int = 32, max_frames: int | None = None, seed: int = 0,
                frame_stride: int = 1) -> dict[str, np.ndarray]:
    """Every training sample of the datasets under root, in memory, as arrays with a leading frame axis.

    max_frames: keep a uniformly random subset of that many samples (seeded), in dataset order.
    frame_stride: keep every frame_stride-th observation of each episode, at an offset of its seed
    (neighbouring frames at 20 Hz are near copies, so more episodes at a stride fit the same memory);
    the action chunks still hold every step.
    """
    if horizon < 1:
        raise ValueError(f"horizon: expected >= 1, got {horizon}")
    if frame_stride < 1:
        raise ValueError(f"frame_stride: expected >= 1, got {frame_stride}")
    parts = []
    for d in dataset_dirs(root, tasks, configs):
        for shard in read_dataset(d):
            parts.append(_samples(shard, horizon, frame_stride))
    if not parts:
        raise ValueError(f"root: the datasets under {root!r} hold no kept episodes")
    # Key by key, each key's shard pieces freed as it is joined, then their heap pages handed back: the
    # pieces are small enough for malloc's heap, and left there they kept twice the arrays resident
    # (touch2k's 47k frames: 11.0 GB resident for 4.9 GB of arrays; benchmarks/perf/loader_memory.py).
    frames = {}
    for k in list(parts[0]):
        frames[k] = np.concatenate([p.pop(k) for p in parts])
        _release_freed_heap()
    if max_frames is not None and max_frames < len(frames["state"]):
        keep = np.sort(np.random.default_rng(seed).choice(len(frames["state"]), max_frames, replace=False))
        frames = {k: v[keep] for k, v in frames.items()}
    return frames


def _release_freed_heap() -> None:
    """glibc's malloc_trim(0): return freed heap pages to the OS (a no-op where there is no glibc)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def iterate_batches(root: str, batch_size: int, *, horizon: int = 32, seed: int | None = 0,
                    epochs: int | None = 1, tasks: Sequence[str] | None = None,
                    configs: Sequence[str] | None = None) -> Iterator[dict[str, np.ndarray]]:
    """Shuffled full batches (BatchSampler order: the trainer's), epoch by epoch.

    seed None: a fresh random order; epochs None: forever. Deterministic for a given seed.
    """
    frames = load_frames(root, tasks, configs, horizon=horizon)
    sampler = BatchSampler(len(frames["state"]), batch_size,
                           np.random.SeedSequence().entropy if seed is None else seed)
    steps = itertools.count() if epochs is None else range(epochs * sampler.per_epoch)
    for i in steps:
        idx = sampler.indices(i)
        yield {k: v[idx] for k, v in frames.items()}


class BatchSampler:
    """Deterministic shuffled batches: batch i of epoch e from permutation(seed, e); resumable by i.

    Every sample appears at most once per epoch (the last partial batch is dropped).
    """

    def __init__(self, n: int, batch: int, seed: int):
        if n < 1 or batch < 1:
            raise ValueError(f"BatchSampler: expected n >= 1 frames and batch >= 1, got n={n}, batch={batch}")
        self.n, self.batch, self.seed = n, batch, seed
        self.per_epoch = max(n // batch, 1)

    def indices(self, i: int) -> np.ndarray:
        epoch, j = divmod(i, self.per_epoch)
        perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        if self.n < self.batch:  # fewer frames than a batch: sample with replacement inside the epoch
            perm = np.resize(perm, self.batch)
        return np.sort(perm[j * self.batch : (j + 1) * self.batch])


def prefetch(make: Callable[[int], object], steps: Iterable[int], depth: int = 3) -> Iterator[object]:
    """make(i) for each i of steps, in order, computed up to `depth` steps ahead in worker threads.

    Why: a training step's batch is gathered and converted on the host (NumPy, which releases the GIL);
    done inline it serialises with the device's step, which on a GPU then waits on the host. The batches
    are those of the inline loop (make is deterministic in i), so a run is unchanged. depth 0: inline.
    """
    if depth < 0:
        raise ValueError(f"prefetch depth: expected >= 0, got {depth}")
    if depth == 0:
        yield from map(make, steps)
        return
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=depth, thread_name_prefix="prefetch")
    pending: collections.deque = collections.deque()
    steps = iter(steps)
    try:
        for i in itertools.islice(steps, depth):
            pending.append(pool.submit(make, i))
        while pending:
            batch = pending.popleft().result()
            for i in itertools.islice(steps, 1):
                pending.append(pool.submit(make, i))
            yield batch
    finally:  # a loop that stops early (a time budget) leaves no batch being built
        pool.shutdown(wait=True, cancel_futures=True)


def norm_stats(root: str, tasks: Sequence[str] | None = None, configs: Sequence[str] | None = None,
               horizon: int = 32):
    """State/action normalisation statistics (graft_jax.train.normalize.NormStats) of the datasets."""
    frames = load_frames(root, tasks, configs, horizon=horizon)
    return fit_norm_stats(frames["state"], frames["actions"])


def _samples(shard, horizon: int, frame_stride: int = 1) -> dict[str, np.ndarray]:
    """One shard's frames with their action chunks [N, horizon, 8] (padded past each episode's end),
    every frame_stride-th frame of an episode kept (from an offset of its seed)."""
    start, length = shard["ep_start"], shard["ep_length"]
    episode, step = shard["episode"], shard["step"]
    last = start[episode] + length[episode] - 1  # [N] index of each frame's episode's last frame
    idx = np.arange(len(step))[:, None] + np.arange(horizon)[None]  # [N, horizon]
    is_pad = idx > last[:, None]
    actions = shard["action"][np.minimum(idx, last[:, None])]
    keep = (step + shard["ep_seed"][episode]) % frame_stride == 0
    out = {k: shard[k][keep] for k in (*FRAME_KEYS, *OPTIONAL_FRAME_KEYS) if k in shard}
    out |= {"actions": actions[keep].astype(np.float32), "action_is_pad": is_pad[keep],
            "episode_seed": shard["ep_seed"][episode][keep], "step": step[keep],
            "instruction": shard["instruction"][episode][keep], "task": shard["task"][episode][keep]}
    return out
