"""Policies the graft attaches to. One folder per host (hosts/pi05: the pi0.5-like flow-matching policy).

Hosts import graft_jax; graft_jax never imports hosts. Nothing here imports benchmarks, mujoco or rerun.
"""
