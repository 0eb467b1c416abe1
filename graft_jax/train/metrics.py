"""Training-run logging: JSONL metrics (one object per line) and a tqdm bar with loss, steps/s, ETA.

Imports nothing of hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from typing import Any

import numpy as np


class MetricsLog:
    """Append-only JSONL file; values are converted to Python floats/ints before writing."""

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)

    def write(self, record: Mapping[str, Any]) -> None:
        line = json.dumps({k: _plain(v) for k, v in record.items()})
        with open(self.path, "a") as f:
            f.write(line + "\n")

    def read(self) -> list[dict[str, Any]]:
        if not os.path.exists(self.path):
            return []
        with open(self.path) as f:
            return [json.loads(line) for line in f if line.strip()]


class Progress:
    """tqdm over [start, total) steps; `update(step, metrics)` shows loss and steps/s (tqdm gives ETA)."""

    def __init__(self, total: int, start: int = 0, desc: str = "train", disable: bool | None = None):
        from tqdm.auto import tqdm  # the [bench] extra: a training run's bar, not the core install

        self._bar = tqdm(total=total, initial=start, desc=desc, dynamic_ncols=True, disable=disable)
        self._t0, self._s0, self._last = time.perf_counter(), start, start

    def update(self, step: int, metrics: Mapping[str, Any] | None = None) -> float:
        """Advance to `step`; returns steps/s since the start of this run (compile included)."""
        self._bar.update(step - self._last)
        self._last = step
        rate = (step - self._s0) / max(time.perf_counter() - self._t0, 1e-9)
        post = {"steps/s": f"{rate:.2f}"}
        if metrics:
            post.update({k: f"{_plain(v):.4g}" for k, v in metrics.items() if np.ndim(v) == 0})
        self._bar.set_postfix(post, refresh=False)
        return rate

    def close(self) -> None:
        self._bar.close()


def _plain(v: Any) -> Any:
    if isinstance(v, (str, bool, int, float)) or v is None:
        return v
    a = np.asarray(v)
    if a.ndim == 0:
        return a.item()
    return a.tolist()
