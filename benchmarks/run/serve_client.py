"""Drive one MJX episode through a policy server (benchmarks.run.serve): the robot side of the protocol.

    pip install --no-deps --target /tmp/openpi_client openpi-client==0.1.2   # pins numpy<2, runs on 2
    PYTHONPATH=$PWD:/tmp/openpi_client python -m benchmarks.run.serve_client --port 8000 --task touch_top \
        [--config clean] [--seed 4000000] [--n-exec 8] [--client openpi|wire] [--out ep.npz] [--wait-s 600]

Each chunk: observe the world (render RGB-D + calibration, benchmarks.tasks.batched_env with one world),
send it in the wire layout (benchmarks.wire.to_wire), execute the first --n-exec actions of the reply,
until the task succeeds or its episode_steps run out. --client openpi uses the published
openpi_client.websocket_client_policy.WebsocketClientPolicy, --client wire the in-tree benchmarks.wire.Client
(the same bytes). --out keeps every observation sent and every chunk received (npz).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from benchmarks import wire
from benchmarks.tasks import batched_env


def connect(host: str, port: int, client: str, wait_s: float = 0.0):
    """(client with .infer(obs) -> dict, server metadata); retries a refused connection for wait_s
    (a server compiles its batch sizes before it listens; openpi-client 0.1.2 tries once)."""
    if client == "openpi":
        try:
            from openpi_client.websocket_client_policy import WebsocketClientPolicy
        except ImportError as e:
            raise SystemExit(f"--client openpi needs openpi-client on the path (docstring): {e}") from e
    deadline = time.monotonic() + wait_s
    while True:
        try:
            if client == "wire":
                c = wire.Client(host, port)
                return c, c.metadata
            c = WebsocketClientPolicy(host=host, port=port)
            return c, c.get_server_metadata()
        except OSError:  # ConnectionRefusedError: not listening yet
            if time.monotonic() > deadline:
                raise
            time.sleep(1.0)


def run_episode(client, metadata: dict, task: str, config: str, seed: int, n_exec: int | None = None
                ) -> dict[str, np.ndarray]:
    """Observations sent (batched along chunks), chunks received [c H A], success and goal error."""
    hw, horizon = tuple(metadata["image_size"]), int(metadata["action_horizon"])
    n_exec = n_exec or max(horizon // 2, 1)
    sim = batched_env(task, config, hw)
    env, state = sim.env, sim.reset(jax.random.PRNGKey(seed)[None])  # one world
    sent, chunks = [], []
    for _ in range(-(-env.episode_steps // n_exec)):
        frame = {k: np.asarray(v)[0] for k, v in sim.observe(state).items()}
        chunk = np.asarray(client.infer(wire.to_wire(frame, env.instruction))["actions"], np.float32)
        if chunk.shape != (horizon, int(metadata["action_dim"])):
            raise ValueError(f"actions: expected [{horizon}, {metadata['action_dim']}], got {chunk.shape}")
        sent.append(frame)
        chunks.append(chunk)
        state = sim.execute(state, jnp.asarray(chunk)[None], n_exec)
        if bool(np.asarray(state.done)[0]):
            break
    error = float(np.asarray(sim.goal_error(state))[0])
    out = {k: np.stack([f[k] for f in sent]) for k in sent[0]}
    return {**out, "chunks": np.stack(chunks), "success": np.asarray(state.success)[0], "goal_error": error}


@dataclasses.dataclass(frozen=True)
class ClientArgs:
    port: int = 8000
    host: str = "127.0.0.1"
    task: str = "touch_top"
    config: Literal["clean", "randomized"] = "clean"
    seed: int = 4_000_000  # the reset key's seed (the first test seed)
    n_exec: int | None = None  # executed prefix of each chunk; None: horizon // 2 (benchmarks.run.evaluate's)
    client: Literal["openpi", "wire"] = "openpi"
    out: str | None = None  # npz of the observations sent and the chunks received
    wait_s: float = 600.0  # how long to retry while the server is still starting


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(ClientArgs, args=argv, description=__doc__.splitlines()[0])
    client, metadata = connect(args.host, args.port, args.client, args.wait_s)
    print(f"server: {metadata}", flush=True)
    ep = run_episode(client, metadata, args.task, args.config, args.seed, args.n_exec)
    print(f"{args.task}/{args.config} seed {args.seed}: {len(ep['chunks'])} chunks, success "
          f"{bool(ep['success'])}, {100 * ep['goal_error']:.1f} cm from the goal", flush=True)
    if args.out:
        np.savez(args.out, **ep)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
