"""benchmarks.analysis.diagnostics: the ridge probe, the target-cell projection and the attention statistics
against float64 closed forms, then delta_ratio / attention / the attention pictures / the CLI on a tiny
trained graft run.

    JAX_PLATFORMS=cpu PYTHONPATH=. .venv/bin/python -m pytest tests/test_diagnostics.py -q

The tiny run (tests/conftest.py's session graft: 2 steps saved at both, on a 2-step base) and 16 rendered
reset frames of touch_top dominate the time (compiles); the closed-form tests take milliseconds.
"""

import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.analysis import attention_pictures as AP
from benchmarks.analysis import diagnostics as D
from graft_jax import geometry

GRID, IMAGE = (18, 24), (72, 96)
P = GRID[0] * GRID[1]


def test_linear_probe_recovers_a_known_linear_map():
    """Noise-free Y = X W + b: the CV picks the weakest ridge, so R^2 = 1 and (W, b) come back."""
    r = np.random.default_rng(0)
    X = r.normal(size=(300, 6)) * np.array([1.0, 3.0, 0.1, 10.0, 1.0, 0.5]) + 2.0
    W, b = r.normal(size=(6, 3)), r.normal(size=3)
    out = D.linear_probe(X, X @ W + b)
    assert out["alpha"] == D.ALPHAS[0] and (out["n_train"], out["n_test"]) == (225, 75)
    np.testing.assert_allclose(out["r2_axes"], 1.0, atol=1e-9)
    # ridge shrinks by alpha n / s^2 ~ 1e-8 relative: the fit is the float64 closed form W, b
    np.testing.assert_allclose(out["coef"], W, rtol=0, atol=1e-6)
    np.testing.assert_allclose(out["intercept"], b, rtol=0, atol=1e-5)
    again = D.linear_probe(X, X @ W + b)
    assert again["r2_axes"] == out["r2_axes"] and again["alpha"] == out["alpha"]


def test_linear_probe_on_independent_noise_reads_nothing():
    """Targets independent of the features: held-out R^2 ~ 0 (predicting the training mean gives
    -(1/(n_test - 1) + 1/n_train) ~ -0.01 on average), with a strong ridge chosen by CV."""
    r = np.random.default_rng(1)
    out = D.linear_probe(r.normal(size=(600, 8)), r.normal(size=(600, 3)))
    assert -0.05 < out["r2"] < 0.02 and all(-0.08 < v < 0.03 for v in out["r2_axes"])
    assert out["alpha"] >= 1.0


def test_linear_probe_refuses_bad_input():
    with pytest.raises(ValueError, match="features/targets"):
        D.linear_probe(np.zeros((10, 2)), np.zeros((9, 3)))
    with pytest.raises(ValueError, match="features/targets: expected finite"):
        D.linear_probe(np.full((40, 2), np.nan), np.zeros((40, 3)))
    with pytest.raises(ValueError, match="features: 12 samples are too few"):
        D.linear_probe(np.zeros((12, 2)), np.zeros((12, 3)))


def _camera(r, n):
    """n random pinhole cameras (OpenCV frame) ~0.9 m above points near the origin, looking down."""
    K = np.tile(np.array([[80.0, 0, 47.5], [0, 80.0, 35.5], [0, 0, 1]]), (n, 1, 1))
    K[:, 0, 0] += r.uniform(-5, 5, n)
    T = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        a = r.uniform(-0.2, 0.2, 3)
        Rx = np.array([[1, 0, 0], [0, np.cos(a[0]), -np.sin(a[0])], [0, np.sin(a[0]), np.cos(a[0])]])
        Rz = np.array([[np.cos(a[2]), -np.sin(a[2]), 0], [np.sin(a[2]), np.cos(a[2]), 0], [0, 0, 1]])
        T[k, :3, :3] = Rz @ Rx @ np.diag([1.0, -1.0, -1.0])  # z forward = world down
        T[k, :3, 3] = [r.uniform(-0.1, 0.1), r.uniform(-0.1, 0.1), 0.9]
    return K, T


def test_target_cells_match_a_numpy_pinhole_and_the_bank_grid():
    r = np.random.default_rng(2)
    n = 200
    K, T = _camera(r, n)
    pts = np.concatenate([r.uniform(-0.4, 0.4, (n, 2)), r.uniform(0.0, 0.2, (n, 1))], 1)
    got = D.target_cells(pts, K, T, GRID, IMAGE)
    cam = np.stack([(np.linalg.inv(T[k]) @ np.append(pts[k], 1.0))[:3] for k in range(n)])
    u = K[:, 0, 0] * cam[:, 0] / cam[:, 2] + K[:, 0, 2]
    v = K[:, 1, 1] * cam[:, 1] / cam[:, 2] + K[:, 1, 2]
    np.testing.assert_allclose(got["uv"], np.stack([u, v], 1), rtol=0, atol=1e-9)
    col, row = np.rint(u), np.rint(v)  # the nearest pixel (no sample sits on a .5 tie)
    inside = (row >= 0) & (row < IMAGE[0]) & (col >= 0) & (col < IMAGE[1])
    assert 0 < inside.sum() < n and np.array_equal(got["in_view"], inside)
    want = (row * GRID[0] // IMAGE[0]) * GRID[1] + col * GRID[1] // IMAGE[1]
    np.testing.assert_array_equal(got["cell"], np.where(inside, want, -1))
    # Round trip through the bank's own geometry: the point each cell back-projects to lies in that cell.
    pix = geometry.grid_pixels(GRID, IMAGE)
    depth = r.uniform(0.5, 1.2, P)
    back = np.asarray(geometry.backproject(jnp.asarray(depth), jnp.asarray(K[0]), jnp.asarray(T[0]), pix)[0])
    cells = D.target_cells(back, np.repeat(K[:1], P, 0), np.repeat(T[:1], P, 0), GRID, IMAGE)["cell"]
    np.testing.assert_array_equal(cells, np.arange(P))
    behind = D.target_cells(np.array([[0.0, 0.0, 2.0]]), K[:1], T[:1], GRID, IMAGE)
    assert behind["cell"][0] == -1 and not behind["in_view"][0]


def test_attention_stats_closed_forms():
    """Uniform rows: cell mass 1/P, 3x3 mass 9/P (interior), 6/P (edge), 4/P (corner), entropy ln P;
    a one-hot row on the cell: mass 1, entropy 0; a cell out of view (-1): no mass."""
    cells = jnp.array([5 * 24 + 7, 0 * 24 + 7, 17 * 24 + 23, -1])
    uniform = jnp.full((4, 2, 3, P), 1.0 / P)
    mass, mass_nbr, ent = (np.asarray(x, np.float64) for x in D.attention_stats(uniform, cells, GRID))
    np.testing.assert_allclose(mass[:3], 1.0 / P, rtol=1e-6)
    np.testing.assert_allclose(mass_nbr[:, 0, 0], [9 / P, 6 / P, 4 / P, 0.0], rtol=1e-6)
    np.testing.assert_allclose(ent, np.log(P), rtol=1e-6)
    assert np.all(mass[3] == 0.0)
    onehot = jnp.broadcast_to(jnp.eye(P)[cells[:3]][:, None, None], (3, 2, 3, P))
    mass, mass_nbr, ent = D.attention_stats(onehot, cells[:3], GRID)
    assert np.all(np.asarray(mass) == 1.0) and np.all(np.asarray(mass_nbr) == 1.0)
    assert np.all(np.asarray(ent) == 0.0)


def test_object_masks_and_distractor_attention_closed_forms():
    """object_masks: each active distractor's mask is the 3x3 of its projected cell minus the target's
    cells, an inactive one's is empty. distractor_attention: uniform attention gives every object its
    cells' share and never puts the target first (ties); attention on the target's cells alone puts it
    first on every frame; chance is the mean 1 / (1 + distractors shown)."""
    r = np.random.default_rng(5)
    n = 6
    K, T = _camera(r, n)
    K, T = np.repeat(K[:1], n, 0), np.repeat(T[:1], n, 0)  # one camera: cells from known points below
    pix = np.asarray(geometry.grid_pixels(GRID, IMAGE))
    at = lambda cell: np.asarray(geometry.backproject(  # noqa: E731  the world point a cell stands for
        jnp.full((1,), 0.9), jnp.asarray(K[0]), jnp.asarray(T[0]), jnp.asarray(pix[cell][None]))[0][0])
    t_cell, d_cells = 5 * 24 + 7, [[5 * 24 + 9, 12 * 24 + 3, 0], [9 * 24 + 12, 0, 0]] * 3
    frames = {"K": K[:, None], "T_cam_to_world": T[:, None], "target": np.stack([at(t_cell)] * n),
              "distractors": np.array([[at(c) for c in row] for row in d_cells]),
              "distractor_on": np.array([[True, True, False], [True, False, False]] * 3)}
    target, dis = D.object_masks(frames, GRID, IMAGE)
    nbr = lambda c: np.asarray(D._cell_masks(jnp.array([c]), GRID)[1][0], np.float64)  # noqa: E731
    np.testing.assert_array_equal(target, np.stack([nbr(t_cell)] * n))
    np.testing.assert_array_equal(dis[0, 0], nbr(5 * 24 + 9) * (1 - nbr(t_cell)))  # 3 cells overlap
    assert dis[0, 0].sum() == 6 and dis[0, 1].sum() == 9 and dis[0, 2].sum() == 0 and dis[1, 1].sum() == 0
    uniform = np.full((n, 2, P), 1.0 / P)
    res = D.distractor_attention(uniform, target, dis)
    assert res["frames"] == n and res["target_first"] == [0.0, 0.0]
    np.testing.assert_allclose(res["mass_3x3_target"], 9 / P)
    np.testing.assert_allclose(res["mass_3x3_per_distractor"], (7.5 + 9) / 2 / P)  # (6 + 9) / 2, then 9
    assert res["chance_first"] == pytest.approx((1 / 3 + 1 / 2) / 2)
    on_target = np.broadcast_to((target / 9.0)[:, None], (n, 2, P))
    assert D.distractor_attention(on_target, target, dis)["target_first"] == [1.0, 1.0]
    assert D.distractor_attention(uniform, target, np.zeros((n, 0, P))) == {"frames": 0}


@pytest.fixture(scope="module")
def frames():
    return D.probe_frames(["touch_top"], ["clean"], "3000000:16", IMAGE)


def test_probe_frames_target_geometry(frames):
    """touch_top's target is the box's top centre: seen from overhead, the rendered depth at its
    projected pixel is its optical-axis depth; rel = target - left TCP (the acting arm)."""
    assert len(frames["rel"]) == 16 and frames["seed"].tolist() == list(range(3_000_000, 3_000_016))
    np.testing.assert_array_equal(frames["arm"], 0)
    np.testing.assert_allclose(frames["rel"], frames["target"] - frames["state"][:, 0:3], atol=1e-6)
    K, T = frames["K"][:, 0].astype(np.float64), frames["T_cam_to_world"][:, 0].astype(np.float64)
    c = D.target_cells(frames["target"], K, T, GRID, IMAGE)
    assert c["in_view"].all()
    z = np.einsum("nji,nj->ni", T[:, :3, :3], frames["target"] - T[:, :3, 3])[:, 2]
    row, col = (np.floor(c["uv"][:, k] + 0.5).astype(int) for k in (1, 0))
    seen = frames["depth_mm"][np.arange(16), 0, row, col] * 1e-3
    assert np.abs(seen - z).max() < 0.002  # mm depth of the top face, up to its slope over one pixel
    with pytest.raises(ValueError, match="test seeds"):
        D.probe_frames(["touch_top"], ["clean"], "4000000:2", IMAGE)
    with pytest.raises(ValueError, match="tasks"):
        D.probe_frames(["no_such_task"], ["clean"], "3000000:2", IMAGE)


@pytest.mark.slow  # compiles the Randomized world's reset and renderer (~30 s)
def test_probe_frames_record_the_randomized_distractors():
    """Randomized scenes activate distractor slots 0..count-1 (count 1-3: slot 0 always) and rest them on
    the table, clear of the target; parked ones sit at benchmarks.sim.world.PARK. Clean ones have none,
    padded to the same slots when both configs are probed together."""
    from benchmarks.sim.world import PARK

    f = D.probe_frames(["touch_top"], ["clean", "randomized"], "3000000:6", IMAGE)
    on, xyz, clean = f["distractor_on"], f["distractors"], np.asarray(f["config"]) == "clean"
    assert on.shape == (12, 3) and xyz.shape == (12, 3, 3)
    assert not on[clean].any() and np.all(xyz[clean] == 0.0)
    r_on, r_xyz = on[~clean], xyz[~clean]
    assert r_on[:, 0].all() and np.all(np.diff(r_on.astype(int), axis=1) <= 0)  # a prefix of the slots
    parked = np.array(PARK) + np.array([[0.2 * i, 0.0, 0.0] for i in range(3)])  # world.py's parking poses
    np.testing.assert_allclose(np.where(r_on[..., None], parked, r_xyz), np.broadcast_to(parked, r_xyz.shape),
                               atol=1e-5)
    assert np.all(np.abs(r_xyz[r_on][:, 2]) < 0.1)  # on the table (its top is near z = 0)
    gap = np.linalg.norm(r_xyz[:, :, :2] - f["target"][~clean, None, :2], axis=-1)
    assert np.all(gap[r_on] > 0.115 - 1e-6)  # reset keeps them 11.5 cm from the box's centre


@pytest.fixture(scope="module")
def graft_run(checkpoints):
    """The session's tiny graft run (tests/conftest.py's checkpoints: a 2-step pi05_tiny graft saved at both
    steps, on a 2-step base), shared with test_evaluate and test_serve instead of training one of its own."""
    tmp, _, graft = checkpoints
    return tmp, graft["run_dir"]


def test_delta_ratio_and_attention_on_a_tiny_run(graft_run, frames):
    from benchmarks.policy import load_policy

    tmp, run = graft_run
    diag = D.diagnose(run, frames, num_steps=2, batch_size=8)
    dr = diag["delta_ratio"]
    assert dr["steps"] == [1, 2] and dr["blocks"] == [2] and "keeps the last 2" in dr["note"]
    for s in ("1", "2"):
        assert len(dr["ratio"][s]) == 1 and np.isfinite(dr["ratio"][s][0]) and dr["ratio"][s][0] > 0
    # The same number from the captured H and Delta, in float64 NumPy: mean over steps, tokens, frames.
    pol = load_policy(run)
    cap = D.measure([pol], frames, num_steps=2, batch_size=8, states=True)[0]
    H, delta = cap["H"].astype(np.float64), cap["delta"].astype(np.float64)  # [S M N t D]
    assert H.shape == (2, 1, 16, 8, 32)
    want = (np.linalg.norm(delta, axis=-1) / np.linalg.norm(H, axis=-1)).mean(axis=(0, 2, 3))
    np.testing.assert_allclose(dr["ratio"]["2"], want, rtol=1e-5)
    at = diag["attention"]
    assert at["step"] == 2 and at["frames_in_view"] == 16 and at["num_tokens"] == P
    assert at["uniform_cell"] == 1 / P and 4 / P <= at["uniform_3x3"] <= 9 / P
    m, m3, e = (np.asarray(at[k]) for k in ("mass_cell", "mass_3x3", "entropy"))
    assert m.shape == (1, 2) and np.all((0 < m) & (m < m3) & (m3 < 1))
    assert np.all((0 < e) & (e <= at["entropy_max"] + 1e-5)) and at["entropy_max"] == pytest.approx(np.log(P))
    for k in ("bank", "prefix_out", "prefix_embed"):
        assert len(diag["readout"][k]["r2_axes"]) == 3 and diag["readout"][k]["n_test"] == 4


def test_cli_writes_json_and_png(graft_run):
    tmp, run = graft_run
    out = tmp / "res" / "diagnostics.json"
    D.main(["--run-dir", run, "--seeds", "3000000:16", "--num-steps", "2", "--batch-size", "8",
            "--tasks", "touch_top", "--configs", "clean", "--out", str(out)])
    res = json.loads(out.read_text())
    assert res["seeds"] == "3000000:16"
    assert res["command"].startswith("python -m benchmarks.analysis.diagnostics")
    assert set(res) >= {"readout", "delta_ratio", "attention", "device", "date"}
    assert not os.path.isabs(res["plot"]) and res["plot"].endswith("diagnostics.png")  # repo-relative
    assert os.path.getsize(os.path.join(D.ROOT, res["plot"])) > 10_000
    pics = res["pictures"]["checkpoints"]  # --pictures 4 (the default): one PNG per kept checkpoint
    assert [c["step"] for c in pics] == [1, 2] and len(res["pictures"]["frames"]) == 4
    assert res["pictures"]["maps_file"] == "diagnostics_pictures.npz" and "maps" not in pics[0]
    maps = D.picture_maps(str(out))  # beside the JSON, float16
    for c in pics:
        assert not os.path.isabs(c["png"]) and c["png"].endswith(f"attention_step{c['step']}.png")
        assert os.path.getsize(os.path.join(D.ROOT, c["png"])) > 10_000
        assert maps[c["step"]].shape == (4, 1, 3, *GRID)
        np.testing.assert_allclose(maps[c["step"]].sum((-2, -1)), 1.0, rtol=3e-3)  # each view's map sums to 1
    from benchmarks.run.experiment import diagnostics_markdown  # report.md's lines read this very file

    text = diagnostics_markdown(res)
    assert f"bank tokens {res['readout']['bank']['r2']:.3f}" in text and f"block {res['blocks']}" in text


def test_invariant_cli_reads_the_run_benchmarks_train_wrote(graft_run, capsys):
    """python -m graft_jax.invariant --checkpoint on this module's trained graft run (benchmarks.run.train's
    own checkpoint format), at the latest step and by number: strict, exactly zero drift with zero banks."""
    from benchmarks import policy
    from graft_jax.invariant import main as invariant_main

    _, run_dir = graft_run
    blocks = policy.host_config("pi05_tiny").graft.num_blocks
    for argv in ([], ["--step", "1"]):  # latest (2) and the first save
        assert invariant_main(["--checkpoint", run_dir, *argv]) == 0
        out = capsys.readouterr().out
        assert f"(mode strict, {blocks} blocks, float32 params)" in out and out.count(" ok\n") == blocks
        assert "criterion strict: PASS (max drift with zero banks 0.000e+00) in float32" in out


@functools.partial(jax.jit, static_argnums=(0, 4))
def _view_attention_by_hand(graphdef, params, obs, noise, num_steps: int):
    """Every grafted block's graft.view_attention [S M b V h t p] on the H that hosts.velocity(capture=list)
    hands out, along the host's Euler sampler from noise (kappa 1), one unrolled step at a time."""
    import hosts
    from benchmarks import policy

    model = policy.merge(graphdef, params)
    ctx = hosts.encode(model, obs)
    kv = hosts.bank_kv(model, obs, hosts.make_banks(model, obs, "graft"))
    b, dt = noise.shape[0], -1.0 / num_steps
    x, t, out = noise, jnp.float32(1.0), []
    for _ in range(num_steps):
        cap: list = []
        v = hosts.velocity(model, ctx, x, jnp.broadcast_to(t, (b,)), kv, jnp.ones((b,), jnp.float32),
                           capture=cap)
        out.append(jnp.stack([model.graft.view_attention(i, H, kv) for i, (H, _) in enumerate(cap)]))
        x, t = x + dt * v.astype(x.dtype), t + dt
    return jnp.stack(out)


def test_attention_pictures_draw_the_view_attention(graft_run, frames):
    """The maps of the attention pictures (diagnose's JSON, then drawn) are graft.view_attention on the H
    the host's velocity captures, mean over Euler steps, heads and action tokens, to 1e-5; one PNG per
    kept checkpoint; a PNG pixel is the alpha blend of the view's RGB and the colour of its map cell, and
    the target's 3x3 outline is white."""
    import matplotlib
    import matplotlib.image

    from benchmarks import policy
    from benchmarks.policy import load_policy

    tmp, run = graft_run
    diag = D.diagnose(run, frames, parts=("pictures",), num_steps=2, batch_size=8, pictures=4)
    pic = diag["pictures"]
    assert pic["frames"] == [0, 5, 10, 15] and pic["views"] == ["overhead", "left_wrist", "right_wrist"]
    assert [c["step"] for c in pic["checkpoints"]] == [1, 2] and pic["blocks"] == [2]
    out = tmp / "pictures"
    out.mkdir()
    paths = D.plot_attention(diag, frames, str(out / "diagnostics"))
    assert sorted(os.listdir(out)) == ["diagnostics_attention_step1.png", "diagnostics_attention_step2.png"]
    assert [c["png"] for c in pic["checkpoints"]] == paths
    # Independently: the latest checkpoint on the first batch of 8 frames, with measure's noise of that
    # batch (fold_in(PRNGKey(seed 0), batch start 0)); picture frame 1 is frame 5, row 5 of the batch.
    pol = load_policy(run)
    cfg = pol.host_cfg
    raw = {k: (v[:8] if isinstance(v, list) else np.asarray(v)[:8]) for k, v in frames.items()}
    obs, _ = policy.to_batch(raw, cfg, pol.norm, *pol.frozen(raw["rgb"]))
    noise = jax.random.normal(jax.random.fold_in(jax.random.PRNGKey(0), 0), (8, cfg.horizon, cfg.action_dim))
    att = np.asarray(_view_attention_by_hand(pol.graphdef, pol.params, obs, noise, 2), np.float64)
    assert att.shape == (2, 1, 8, 3, 2, cfg.horizon, P)  # [S M b V h t p]
    np.testing.assert_allclose(att.sum(-1), 1.0, rtol=1e-5)
    want = att.mean(axis=(0, 4, 5))  # [M b V P]
    for f, frame in enumerate(pic["frames"][:2]):
        got = np.asarray(pic["checkpoints"][1]["maps"][f], np.float64).reshape(1, 3, P)
        assert np.all(want[:, frame].max(-1) > 1.5 * want[:, frame].min(-1))  # maps with structure
        np.testing.assert_allclose(got, want[:, frame], rtol=0, atol=1e-5)
        np.testing.assert_allclose(got, want[:, frame], rtol=1e-4, atol=0)  # 5 significant digits
    # The PNG: the left-wrist panel of frame 0, block 0, at grid cell (5, 7) (4x4 image pixels a cell)
    ck = pic["checkpoints"][1]
    lay, s = ck["layout"], AP.PICTURE_SCALE
    png = matplotlib.image.imread(paths[1])[..., :3]
    assert png.shape[:2] == tuple(lay["size_hw"]) and lay["panel_hw"] == [IMAGE[0] * s, IMAGE[1] * s]
    y, x = lay["rows"][0] + (5 * 4 + 1) * s, lay["cols"][1] + (7 * 4 + 1) * s
    value = ck["maps"][0][0][1][5][7] * P / pic["colour_max"]
    colour = np.asarray(matplotlib.colormaps[AP.PICTURE_CMAP](min(value, 1.0))[:3])
    rgb = frames["rgb"][0, 1, 5 * 4 + 1, 7 * 4 + 1] / 255.0
    np.testing.assert_allclose(png[y, x], (1 - AP.PICTURE_ALPHA) * rgb + AP.PICTURE_ALPHA * colour,
                               atol=1.01 / 255)
    ci, cj = divmod(pic["cells"][0], GRID[1])  # the 3x3 outline's top-left corner on the overhead panel
    y0, x0 = lay["rows"][0] + max(ci - 1, 0) * 4 * s, lay["cols"][0] + max(cj - 1, 0) * 4 * s
    np.testing.assert_array_equal(png[y0, x0], 1.0)
