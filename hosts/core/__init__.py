"""What the host families share (one copy each): config helpers and run overrides (config), the
observation encoders (encoders), attention and the time embedding (layers), the pytrees, graft attachment,
partitions and batch check (model), and flow matching with the graft's plumbing (flow).

Internal to hosts: benchmarks use the registry (hosts) or a family package (hosts.pi05, hosts.dit).
Imports nothing of benchmarks, mujoco or rerun.
"""
