"""Action/state normalisation fitted on the training split (openpi's quantile normalisation).

x_n = 2 (x - q01) / (q99 - q01) - 1 per dimension, so most of the data lies in [-1, 1] (pi0.5's
discrete state needs that range). A dimension whose spread is below `min_range` (e.g. an arm that
never moves in a task) uses `min_range`, so evaluation noise is not blown up. Stored as JSON in
every checkpoint. Imports nothing of hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np


@dataclasses.dataclass(frozen=True)
class Quantiles:
    q01: tuple[float, ...]
    q99: tuple[float, ...]

    def normalize(self, x):
        lo, span = self._lo_span(x)
        return 2.0 * (x - lo) / span - 1.0

    def unnormalize(self, x):
        lo, span = self._lo_span(x)
        return (x + 1.0) * 0.5 * span + lo

    def _lo_span(self, x):
        lo = np.asarray(self.q01, np.float32)
        if np.shape(x)[-1] != lo.shape[0]:
            raise ValueError(f"normalisation: expected last axis {lo.shape[0]}, got shape {np.shape(x)}")
        return lo, np.asarray(self.q99, np.float32) - lo


@dataclasses.dataclass(frozen=True)
class NormStats:
    """Quantile stats of the proprioceptive state and of the actions."""

    state: Quantiles
    actions: Quantiles

    def to_json(self) -> dict:
        return {
            k: {"q01": list(getattr(self, k).q01), "q99": list(getattr(self, k).q99)}
            for k in ("state", "actions")
        }

    @classmethod
    def from_json(cls, d: Mapping) -> NormStats:
        for k in ("state", "actions"):
            if k not in d or "q01" not in d[k] or "q99" not in d[k]:
                raise ValueError(
                    f"norm_stats: expected {{'state', 'actions'}} each with q01/q99, got {dict(d)}"
                )
        return cls(**{k: Quantiles(tuple(d[k]["q01"]), tuple(d[k]["q99"])) for k in ("state", "actions")})


def fit_quantiles(x: np.ndarray, min_range: float = 1e-2) -> Quantiles:
    """1st/99th percentiles per last-axis dimension over every other axis (float64)."""
    x = np.asarray(x, np.float64).reshape(-1, np.shape(x)[-1])
    if not np.all(np.isfinite(x)):
        raise ValueError("fit_quantiles: input has NaN or inf")
    q01, q99 = np.percentile(x, 1, axis=0), np.percentile(x, 99, axis=0)
    mid, half = (q01 + q99) / 2, np.maximum(q99 - q01, min_range) / 2
    return Quantiles(tuple((mid - half).tolist()), tuple((mid + half).tolist()))


def fit_norm_stats(state: np.ndarray, actions: np.ndarray, min_range: float = 1e-2) -> NormStats:
    return NormStats(state=fit_quantiles(state, min_range), actions=fit_quantiles(actions, min_range))
