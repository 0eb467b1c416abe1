"""Flow matching and the graft's plumbing that every host shares.

openpi's convention (``Pi0.compute_loss`` / ``sample_actions``): t ~ Beta(1.5, 1) * 0.999 + 0.001,
x_t = t eps + (1 - t) A, the velocity target u_t = eps - A, and Euler from t = 1 (noise) to 0 (data) with
dt = -1/n. A host supplies only its velocity v(x_t, t | observation); ``flow_pair``, ``flow_loss``,
``draw_noise`` and ``euler`` do the rest. The graft enters through ``graft_inputs`` (bank K/V once per
observation, kappa once per sample) and ``graft_at`` before every grafted block (graft_jax.host.inject).
``sample_attention_with`` is ``sample_with`` that also returns where the graft looked (the rerun
recording's attention layers): ``euler_sum``, euler's loop summing each step's graft.view_attention.
Imports nothing of benchmarks.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from graft_jax.backbone import frozen_depth, frozen_taps
from graft_jax.bank import BankGeometry, bank_geometry, zero_geometry
from graft_jax.geometry import resample_depth_nearest
from graft_jax.graft import draw_kappa, target_attention_loss, zero_banks
from graft_jax.host import inject
from graft_jax.modes import MODES, Mode  # noqa: F401  (re-exported: hosts.MODES)


def flow_pair(key: Array, A: Float[Array, "b h a"]):
    """(x_t, u_t, t, kappa key) of one training batch: the noise, time and dropout keys split from key."""
    k_noise, k_time, k_kappa = jax.random.split(key, 3)
    noise = jax.random.normal(k_noise, A.shape, A.dtype)
    t = jax.random.beta(k_time, 1.5, 1.0, (A.shape[0],)) * 0.999 + 0.001
    x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * A
    return x_t, noise - A, t, k_kappa


def flow_loss(v_t: Float[Array, "b h a"], u_t: Float[Array, "b h a"]) -> Float[Array, ""]:
    """openpi's loss: the mean over action dims, then over tokens and batch, of (v_t - u_t)^2 in float32."""
    return jnp.mean(jnp.mean(jnp.square(v_t.astype(jnp.float32) - u_t), axis=-1))


def draw_noise(key: Array, batch: int, horizon: int, action_dim: int) -> Float[Array, "b h a"]:
    """N(0, I) start of the sampler. key: one raw key [2] for the batch, or one per sample [b 2]: then
    sample i's noise is normal(key[i], (horizon, action_dim)) whatever the batch holds (a server batching
    requests needs that)."""
    if key.ndim == 2:
        if key.shape[0] != batch:
            raise ValueError(f"key: expected one key [2] or one per sample [{batch}, 2], got {key.shape}")
        return jax.vmap(lambda k: jax.random.normal(k, (horizon, action_dim), jnp.float32))(key)
    return jax.random.normal(key, (batch, horizon, action_dim), jnp.float32)


def euler(
    velocity: Callable[[Array, Array], Array], noise: Float[Array, "b h a"], num_steps: int
) -> Float[Array, "b h a"]:
    """openpi's Euler loop: dt = -1/n, x <- x + dt v(x, t) while t >= -dt/2; velocity(x, t [b])."""
    return euler_sum(lambda x, t: (velocity(x, t), ()), noise, num_steps, ())[0]


def euler_sum(
    velocity: Callable[[Array, Array], tuple[Array, Any]], noise: Float[Array, "b h a"], num_steps: int,
    init: Any,
) -> tuple[Float[Array, "b h a"], Any, Array]:
    """The Euler loop (euler's) whose velocity(x, t [b]) -> (v, terms) also returns terms (a pytree shaped
    like init; () for none) summed over the steps: (x0, sums, number of steps)."""
    dt = -1.0 / num_steps
    b = noise.shape[0]

    def step(carry):
        x, t, acc, n = carry
        v, terms = velocity(x, jnp.broadcast_to(t, (b,)))
        return x + dt * v.astype(x.dtype), t + dt, jax.tree.map(jnp.add, acc, terms), n + 1

    x0, _, acc, n = jax.lax.while_loop(lambda c: c[1] >= -dt / 2, step,
                                       (noise, jnp.asarray(1.0, jnp.float32), init, jnp.int32(0)))
    return x0, acc, n


def make_banks(model, obs, mode: Mode = "graft") -> Float[Array, "b v p d"]:
    """Banks of a batch: built from stop-gradient taps and grid depth; zero (bank_off) or rolled by one
    sample across the batch (bank_shuffle, so every sample reads another sample's banks)."""
    return banks_and_geometry(model, obs, mode)[0]


def banks_and_geometry(model, obs, mode: Mode = "graft") -> tuple[Array, BankGeometry | None]:
    """(make_banks, make_geometry) of a batch, the grid depth resolved once for both."""
    gcfg = model.cfg.graft
    b = obs.images.shape[0]
    if mode == "bank_off":
        return zero_banks(gcfg, b).astype(model.dtype), make_geometry(model, obs, mode)
    if obs.taps is not None:
        taps = tuple(jax.lax.stop_gradient(x) for x in obs.taps)
    elif model.backbone is not None:
        taps = frozen_taps(model.backbone, obs.images)
    else:
        raise ValueError("a grafted host needs obs.taps or a backbone")
    depth = grid_depth(model, obs)
    banks = model.graft.bank(taps, depth, obs.K, obs.T_cam_to_world, model.frame(), obs.wrist_view_ids)
    banks = jnp.roll(banks, 1, axis=0) if mode == "bank_shuffle" else banks
    return banks, make_geometry(model, obs, mode, depth)


def make_geometry(model, obs, mode: Mode = "graft", depth: Array | None = None) -> BankGeometry | None:
    """The cells' end-effector-relative geometry for the graft's geometric bias (None without it): of the
    grid depth (depth, else grid_depth's), rolled with the banks in bank_shuffle (another sample's bank is
    its cells where they were), every cell at the hands in bank_off (no bank, no geometry)."""
    gcfg = model.cfg.graft
    if gcfg is None or not gcfg.geometric_bias:
        return None
    if mode == "bank_off":
        return zero_geometry(gcfg.bank, obs.images.shape[0])
    depth = grid_depth(model, obs) if depth is None else depth
    geo = bank_geometry(depth, obs.K, obs.T_cam_to_world, gcfg.bank, tuple(obs.wrist_view_ids))
    return jax.tree.map(lambda x: jnp.roll(x, 1, axis=0), geo) if mode == "bank_shuffle" else geo


def grid_depth(model, obs) -> Float[Array, "b v gh gw"]:
    """The bank's depth on its grid (metres): measured (obs.depth, resampled nearest) or, with depth_source
    "predicted", the frozen backbone's (obs.predicted_depth when precomputed)."""
    gcfg = model.cfg.graft
    grid = gcfg.bank.grid_hw
    if gcfg.bank.depth_source == "predicted":  # the backbone's own metric depth, on the taps' grid
        if obs.predicted_depth is not None:  # precomputed once per frame, as the taps are
            depth = jax.lax.stop_gradient(obs.predicted_depth)
        elif model.backbone is not None:
            depth = frozen_depth(model.backbone, obs.images)
        else:
            raise ValueError("depth_source: 'predicted' needs obs.predicted_depth or a backbone with "
                             "depth(images); got neither")
        if depth.shape[-2:] != grid:  # tap_pool > 1: nearest onto the bank's grid, as measured depth is
            depth = resample_depth_nearest(depth, grid)
    elif obs.depth.shape[-2:] == grid:
        depth = obs.depth
    else:
        depth = resample_depth_nearest(obs.depth, grid)
    return depth


def bank_kv(model, obs, banks: Float[Array, "b v p d"], geometry: BankGeometry | None = None,
            mode: Mode = "graft"):
    """The graft's bank K/V of these banks; a host whose oracle is "attention" gets the observation's
    oracle weights as its primary attention (perfect selection, the oracle_attention ablation). A graft
    with the geometric bias reads geometry (make_geometry(model, obs, mode) when None)."""
    if geometry is None:
        geometry = make_geometry(model, obs, mode)
    kv = model.graft.bank_kv(banks, geometry)
    if getattr(model.cfg, "oracle", "none") == "attention":
        kv = kv.replace(primary_probs=obs.oracle_attention)
    return kv


def graft_inputs(model, obs, mode: Mode, kappa_key: Array | None):
    """(bank K/V, kappa) of a batch; (None, None) for the base host. kappa: draw_kappa in training, else 1."""
    check_mode(model, mode)
    if model.graft is None or mode == "base":
        return None, None
    b = obs.images.shape[0]
    kv = bank_kv(model, obs, *banks_and_geometry(model, obs, mode))
    kappa = (
        jnp.ones((b,), jnp.float32) if kappa_key is None else draw_kappa(kappa_key, b, model.cfg.graft.p_drop)
    )
    return kv, kappa


def graft_at(model, layer: int, H: Array, graft_kv, kappa, capture: list | None = None) -> Array:
    """H before host block `layer`: H + kappa * Delta if the layer is grafted (graft_jax.host.inject), else
    H. capture (diagnostics): (H, Delta) of each grafted block is appended, Delta before kappa; traced
    arrays, so return them from the same jit trace."""
    blocks = model.grafted_blocks
    if graft_kv is None or layer not in blocks:
        return H
    out, delta = inject(model.graft, blocks.index(layer), H, graft_kv, kappa)
    if capture is not None:
        capture.append((H, delta))
    return out


def check_mode(model, mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode in ("bank_off", "bank_shuffle") and model.graft is None:
        raise ValueError(f"mode={mode!r} needs a grafted host (cfg.graft is None)")


def sample_with(encode: Callable, velocity: Callable, model, obs, key: Array, num_steps: int | None = None,
                mode: Mode = "graft") -> Float[Array, "b horizon a"]:
    """A host's sample_actions from its encode/velocity: the observation and the bank K/V encoded once,
    then euler from draw_noise(key) (one key, or one per sample)."""
    cfg = model.cfg
    noise = draw_noise(key, obs.images.shape[0], cfg.horizon, cfg.action_dim)
    ctx = encode(model, obs)
    gkv, kappa = graft_inputs(model, obs, mode, None)
    return euler(lambda x, t: velocity(model, ctx, x, t, gkv, kappa), noise, num_steps or cfg.num_steps)


def sample_attention_with(encode: Callable, velocity: Callable, model, obs, key: Array,
                          num_steps: int | None = None, mode: Mode = "graft"
                          ) -> tuple[Float[Array, "b horizon a"], Float[Array, "b m v p"]]:
    """sample_with plus where the graft looked while sampling: (actions, attention [b M V P]), the
    attention every grafted block's heads put on each view's P bank tokens (graft.view_attention, view 0
    the primary) on the H that the sampler's own velocity passes it (capture), mean over heads, action
    tokens and Euler steps, float32. Per view, a map sums to 1 over its P cells (softmax per view).
    The same noise, encode, bank K/V and loop as sample_with (euler_sum), so the actions are its actions.
    A ValueError on a host without a graft or in mode "base" (no bank is read)."""
    cfg = model.cfg
    gkv, kappa = graft_inputs(model, obs, mode, None)
    if gkv is None:
        raise ValueError(f"mode: attention needs a grafted host in a bank mode, got mode {mode!r} "
                         f"{'with' if model.graft is not None else 'without'} a graft")
    noise = draw_noise(key, obs.images.shape[0], cfg.horizon, cfg.action_dim)
    ctx = encode(model, obs)

    def v_and_maps(x, t):
        cap: list = []
        v = velocity(model, ctx, x, t, gkv, kappa, cap)
        maps = [model.graft.view_attention(i, H, gkv).mean((2, 3)) for i, (H, _) in enumerate(cap)]
        return v, jnp.stack(maps, axis=1)  # [b M V P]

    b, m = obs.images.shape[0], len(model.grafted_blocks)
    init = jnp.zeros((b, m, cfg.graft.num_views, cfg.graft.bank.num_tokens), jnp.float32)
    x0, total, n = euler_sum(v_and_maps, noise, num_steps or cfg.num_steps, init)
    return x0, total / n.astype(jnp.float32)


def loss_with(encode: Callable, velocity: Callable, model, batch, key: Array, train: bool = True,
              mode: Mode = "graft") -> tuple[Float[Array, ""], dict]:
    """A host's flow-matching loss from its encode/velocity (flow_pair, flow_loss); metrics loss, kappa."""
    obs, actions = batch
    x_t, u_t, t, k_kappa = flow_pair(key, actions.actions)
    ctx = encode(model, obs)
    gkv, kappa = graft_inputs(model, obs, mode, k_kappa if train else None)
    capture = attention_capture(model, gkv, train)
    flow = flow_loss(velocity(model, ctx, x_t, t, gkv, kappa, capture=capture), u_t)
    return with_attention_loss(model, obs, gkv, kappa, capture, flow)


def attention_capture(model, graft_kv, train: bool) -> list | None:
    """The list a training pass fills with each grafted block's (H, Delta) when the graft has an
    attention_loss (GraftConfig); None (nothing captured) otherwise."""
    return [] if train and graft_kv is not None and model.cfg.graft.attention_loss > 0 else None


def with_attention_loss(model, obs, graft_kv, kappa, capture: list | None, flow: Array) -> tuple[Array, dict]:
    """(loss, metrics) of a host's flow loss, plus attention_loss x graft.target_attention_loss of every
    grafted block's primary attention (mean over blocks) when capture holds them."""
    metrics = {"kappa": jnp.mean(kappa) if kappa is not None else jnp.zeros(())}
    if capture is None:
        return flow, {"loss": flow, **metrics}
    if obs.oracle_attention is None:
        raise ValueError("oracle_attention: the graft's attention_loss needs each frame's target cells "
                         "(benchmarks.policy.oracle_inputs, from the shards' privileged target)")
    attn = jnp.mean(jnp.stack([target_attention_loss(model.graft.primary_attention(i, H, graft_kv),
                                                     obs.oracle_attention)
                               for i, (H, _) in enumerate(capture)]))
    loss = flow + model.cfg.graft.attention_loss * attn
    return loss, {"loss": loss, "flow_loss": flow, "attention_loss": attn, **metrics}
