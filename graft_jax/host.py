"""The host contract, written down once: what a host gives the graft and what it gets back.

A host (hosts.pi05.Pi05, hosts.dit.DiT, or yours) offers the graft three things:
  * ``grafted_blocks``: the ids of its blocks that receive the graft, in order; graft block i belongs to
    host block ``grafted_blocks[i]`` (the paper's default: the last third);
  * ``host_width``: the width of the states H those blocks read and write (> the injection width d adds
    the graft's bias-free linear bridges);
  * at each grafted block, before the block runs, its states H [b, t, host_width].
It gets back ``inject``'s H + kappa * Delta_i(H, bank K/V), kappa [b] in {0, 1} the whole-graft dropout
(1 at evaluation), and nothing else: the bank-only interface never reads the host's other tokens, so zero
banks give Delta = 0 bitwise (Proposition 1) and the host is unchanged. Must not import hosts, benchmarks,
mujoco or rerun.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from jaxtyping import Array, Float

from graft_jax.config import GraftConfig, require
from graft_jax.graft import BankKV, Graft


@runtime_checkable
class GraftedHost(Protocol):
    """What a host module exposes to the graft (its ``graft`` attribute is the Graft, or None)."""

    graft: Graft | None

    @property
    def grafted_blocks(self) -> tuple[int, ...]: ...

    @property
    def host_width(self) -> int: ...


def check_host(host: GraftedHost, cfg: GraftConfig) -> None:
    """The graft fits the host: one graft block per grafted host block, and the host's width (ValueError)."""
    blocks = tuple(host.grafted_blocks)
    require(cfg.num_blocks == len(blocks), "graft.num_blocks", cfg.num_blocks,
            f"the number of grafted blocks {blocks}")
    require(cfg.host_width == host.host_width, "graft.host_width", cfg.host_width,
            f"the host's width {host.host_width}")


def inject(
    graft: Graft, i: int, H: Float[Array, "b t w"], kv: BankKV, kappa: Float[Array, " b"]
) -> tuple[Float[Array, "b t w"], Float[Array, "b t w"]]:
    """(H + kappa * Delta_i, Delta_i) at graft block i, in H's dtype; Delta before kappa (diagnostics)."""
    delta = graft.delta(i, H, kv)
    return H + kappa[:, None, None].astype(H.dtype) * delta.astype(H.dtype), delta
