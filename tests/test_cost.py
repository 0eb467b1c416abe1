"""graft_jax.cost: counts from building the modules (eval_shape) vs Eq. param-count and Table param-cost."""

from __future__ import annotations

import dataclasses
import json

from hypothesis import given, settings
from hypothesis import strategies as st

from graft_jax.config import BankConfig, GraftConfig
from graft_jax.cost import bridge_formula, count_params, injection_formula, main


def norms_formula(cfg: GraftConfig) -> int:
    """Our additions per grafted block: per view query LN (2d), K/V norm scale (d), q/k head-norm scales
    (2 d/heads), one gain per head; paper mode adds K/V LN bias, W_K and W_V biases per view and the primary
    W_O bias."""
    d, n, h = cfg.width, cfg.num_views, cfg.num_heads
    per_view = 3 * d + (2 * d // h if cfg.qk_norm else 0) + h
    extra = 3 * d * n + d if cfg.mode == "paper" else 0
    return cfg.num_blocks * (n * per_view + extra)


@settings(max_examples=15, deadline=None)
@given(
    m=st.integers(1, 12),
    n=st.integers(1, 4),
    heads=st.sampled_from([1, 2, 4]),
    dh=st.integers(2, 16),
    host_extra=st.sampled_from([0, 8]),
    mode=st.sampled_from(["strict", "paper"]),
    qk=st.booleans(),
)
def test_injection_equals_formula_for_random_sizes(m, n, heads, dh, host_extra, mode, qk):
    d = heads * dh
    cfg = GraftConfig(
        bank=BankConfig(width=d, tap_channels=(8,), grid_hw=(2, 2), num_views=n),
        num_blocks=m,
        host_width=d + host_extra,
        num_heads=heads,
        mode=mode,
        qk_norm=qk,
    )
    c = count_params(cfg)
    assert c.injection == injection_formula(m, n, d) == m * (6 * n - 2) * d * d
    assert c.norms == norms_formula(cfg)
    assert (
        c.bridges
        == bridge_formula(m, d + host_extra, d)
        == (m * 2 * (d + host_extra) * d if host_extra else 0)
    )
    assert c.total == c.bank + c.injection + c.norms + c.bridges


def test_presets_reproduce_table_param_cost(capsys):
    assert main(["--json"]) == 0
    rows = {r["preset"]: r for r in json.loads(capsys.readouterr().out)}
    assert list(rows) == ["pi05", "xvla", "pi05_vggt", "fastwam", "lingbotva"]
    mio = lambda n: round(n / 1e6, 1)  # noqa: E731 -- the paper's rounding to 0.1M
    d = 1024
    for name in ("pi05", "xvla", "pi05_vggt"):
        assert (
            rows[name]["injection"] == 6 * 16 * d * d and mio(rows[name]["injection"]) == 100.7
        )  # paper 100.7M
    for name in ("fastwam", "lingbotva"):
        assert rows[name]["injection"] == 10 * 16 * d * d == 167_772_160
        # the paper's 168.0M is 10 x its rounded per-block 16.8M; the exact count is 167.8M
        assert mio(rows[name]["injection"]) == 167.8 and round(10 * mio(16 * d * d), 1) == 168.0
    assert rows["lingbotva"]["bridges"] == 10 * 2 * 3072 * 1024 and mio(rows["lingbotva"]["bridges"]) == 62.9
    assert all(rows[n]["bridges"] == 0 for n in ("pi05", "xvla", "pi05_vggt", "fastwam"))
    diff = rows["pi05_vggt"]["bank"] - rows["pi05"]["bank"]
    assert diff == 4 * (2048 - 1536) * 1024 and mio(diff) == 2.1  # paper 48.1M - 46.0M
    assert rows["pi05"]["bank"] == rows["fastwam"]["bank"] == rows["lingbotva"]["bank"]  # one builder for all
    cfg = GraftConfig()
    assert rows["pi05"]["norms"] == norms_formula(cfg)
    assert rows["lingbotva"]["norms"] == norms_formula(dataclasses.replace(cfg, num_blocks=10))
    for r in rows.values():
        assert r["total"] == r["bank"] + r["injection"] + r["norms"] + r["bridges"]
        assert r["paper"]["injection"] in (100.7, 168.0)
