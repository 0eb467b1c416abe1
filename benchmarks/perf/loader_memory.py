"""What the in-memory loader (benchmarks.data.loader.load_frames) costs in RAM, against the bytes of its
arrays.

    python -m benchmarks.perf.loader_memory --root data/touch2k --tasks touch_top --frame-stride 2

Loads once in this process and reports the arrays' bytes (the floor), the peak resident set while loading
(getrusage ru_maxrss) and the resident set after it (/proc/self/statm): what a training process keeps
before it has built a batch. Memory is not noisy the way time is, so a before/after pair may come from two
runs. Linux only (/proc). Writes benchmarks/results/loader_memory_<platform>.json (or --out).
"""

from __future__ import annotations

import dataclasses
import os
import resource
import time

import tyro

from benchmarks.data import loader as reader
from benchmarks.perf import write_record


@dataclasses.dataclass(frozen=True)
class Args:
    root: str = "data/suite"
    tasks: tuple[str, ...] = ("touch_top",)
    frame_stride: int = 1
    horizon: int = 16  # the mini hosts' action chunk
    out: str | None = None


def resident_gb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e9


def main(a: Args) -> dict:
    t0 = time.perf_counter()
    frames = reader.load_frames(a.root, tasks=a.tasks, horizon=a.horizon, frame_stride=a.frame_stride)
    wall = time.perf_counter() - t0
    arrays = sum(v.nbytes for v in frames.values()) / 1e9
    row = {"frames": len(frames["state"]), "arrays_gb": round(arrays, 3),
           "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, 3),
           "rss_after_gb": round(resident_gb(), 3), "load_s": round(wall, 1)}
    row["rss_after_over_arrays"] = round(row["rss_after_gb"] / arrays, 2)
    row["peak_over_arrays"] = round(row["peak_rss_gb"] / arrays, 2)
    print("| frames | arrays GB | peak RSS GB | RSS after GB | RSS after / arrays | load s |")
    print("|---|---|---|---|---|---|")
    print(f"| {row['frames']} | {row['arrays_gb']} | {row['peak_rss_gb']} | {row['rss_after_gb']} | "
          f"{row['rss_after_over_arrays']} | {row['load_s']} |")
    return write_record("loader_memory", None, a.out, args=dataclasses.asdict(a), **row)


if __name__ == "__main__":
    main(tyro.cli(Args))
