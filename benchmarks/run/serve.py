"""Serve a trained checkpoint over openpi's websocket protocol, for the published `openpi-client`.

    python -m benchmarks.run.serve --checkpoint RUN [--port 8000] [--mode graft|bank_off]
        [--host 127.0.0.1] [--batch-sizes 1 2 4 8] [--batch-window-ms 5] [--num-steps 10] [--seed 0]

    # robot / simulator side (openpi-client 0.1.2, or benchmarks.wire.Client: the same bytes):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    client = WebsocketClientPolicy(host="127.0.0.1", port=8000)
    chunk = client.infer(obs)["actions"]  # [horizon, 8] float32 world targets

Protocol (openpi's scripts/serve_policy.py): on connect the server sends its metadata (msgpack map:
action horizon and dim, camera names in order, image size, whether grafted, mode, the frame params'
hash); then each binary request (an observation, layout in benchmarks/README.md "Serving" and
benchmarks.wire) gets {"actions": float32 [H, A], "server_timing": {...}} or, for a bad request, a text
frame naming the field: openpi's client raises it as RuntimeError and the connection goes on serving.

- Validated requests run through benchmarks.policy.make_actor, the evaluation's own actor (frozen
  taps, then banks and sampler in one jit), so a served chunk is the chunk evaluation would act on.
- Every batch size of --batch-sizes is compiled before the server listens; requests that arrive within
  --batch-window-ms of the first queued one (up to the largest size) are stacked into one call, padded
  to the next compiled size, so no request ever compiles.
- Inference runs on one worker thread; the event loop only decodes, validates, queues and sends, so
  other clients are read and answered while a chunk is computed.
- Noise: the n-th valid request (0-based) of a connection samples with fold_in(PRNGKey(--seed), n),
  whatever batch it lands in (hosts.sample_actions with one key per sample): a chunk is
  reproducible in-process and does not depend on other clients. Bad requests take no index.
- SIGTERM / SIGINT: stop accepting, answer the requests already queued, close connections (1001), exit 0.
GET /healthz answers "OK" (openpi's health check). Binds loopback unless --host says otherwise.
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import hashlib
import http
import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from jaxtyping import Float, UInt32
from websockets.asyncio.server import serve
from websockets.exceptions import ConnectionClosed

from benchmarks import policy, wire
from graft_jax.contract import VIEW_NAMES

MAX_MESSAGE = 2**26  # 64 MiB: three 224x224 RGB-D views are ~1 MB (openpi sets no limit)
DRAIN_S = 30.0  # on SIGTERM, how long queued requests may take to be answered before connections close


@dataclasses.dataclass
class _Request:
    frame: dict[str, Any]
    index: int
    queued: float  # time.perf_counter() when queued
    reply: asyncio.Future


class Batcher:
    """Collects requests for window_s after the first one queued (at most max_batch) into one infer call
    on one worker thread: infer(frames, indices) -> (actions [n H A], the padded batch size)."""

    def __init__(self, infer: Callable[[list, list], tuple[np.ndarray, int]], max_batch: int,
                 window_s: float):
        self.infer, self.max_batch, self.window_s = infer, max_batch, window_s
        self.queue: asyncio.Queue[_Request] = asyncio.Queue()
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="infer")  # one: jax calls stay in order

    async def submit(self, frame: dict[str, Any], index: int) -> tuple[np.ndarray, dict[str, float]]:
        req = _Request(frame, index, time.perf_counter(), asyncio.get_running_loop().create_future())
        await self.queue.put(req)
        return await req.reply

    def _timed_infer(self, frames: list, indices: list) -> tuple[tuple[np.ndarray, int], float]:
        """infer on the worker thread, timed there: the hops to and from the thread are not inference."""
        t0 = time.perf_counter()
        out = self.infer(frames, indices)
        return out, 1e3 * (time.perf_counter() - t0)

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self.queue.get()]
            if self.window_s > 0 and self.queue.qsize() < self.max_batch - 1:
                await asyncio.sleep(self.window_s)  # sleep, then drain: a timed-out get() could drop one
            while len(batch) < self.max_batch and not self.queue.empty():
                batch.append(self.queue.get_nowait())
            start = time.perf_counter()
            try:
                (actions, padded), infer_ms = await loop.run_in_executor(
                    self.pool, self._timed_infer, [r.frame for r in batch], [r.index for r in batch]
                )
            except Exception as e:  # noqa: BLE001 - reported to each client; the server keeps serving
                for r in batch:
                    if not r.reply.done():
                        r.reply.set_exception(e)
                continue
            for r, a in zip(batch, actions, strict=True):
                if not r.reply.done():  # its client may have gone
                    r.reply.set_result((a, {"queue_ms": 1e3 * (start - r.queued), "infer_ms": infer_ms,
                                            "batch_size": len(batch), "padded_batch_size": padded}))


class PolicyServer:
    """A loaded checkpoint behind openpi's websocket protocol (module docstring)."""

    def __init__(self, pol: policy.LoadedPolicy, mode: str = "graft", *, num_steps: int | None = None,
                 batch_sizes: Sequence[int] = (1, 2, 4, 8), batch_window_ms: float = 5.0, seed: int = 0):
        mode = mode if pol.grafted else "base"
        if not batch_sizes or any(not isinstance(s, int) or s < 1 for s in batch_sizes):
            raise ValueError(f"batch_sizes: expected positive ints, got {tuple(batch_sizes)}")
        if batch_window_ms < 0:
            raise ValueError(f"batch_window_ms: expected >= 0, got {batch_window_ms}")
        cfg = pol.host_cfg
        if cfg.num_views != len(VIEW_NAMES):
            raise ValueError(f"checkpoint: expected views {VIEW_NAMES}, got {cfg.num_views} views")
        self.pol, self.mode, self.seed = pol, mode, seed
        self.batch_sizes = tuple(sorted(set(batch_sizes)))
        self.spec = self.spec_of(pol)
        self.act = policy.make_actor(pol, mode, num_steps)
        self._keys = jax.jit(jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i)))
        frame = pol.meta.get("frame")
        self.metadata = {
            "action_horizon": cfg.horizon,
            "action_dim": cfg.action_dim,
            "action_space": "world-frame TCP targets (benchmarks/README.md); absolute, never deltas",
            "state_dim": cfg.state_dim,
            "camera_names": list(VIEW_NAMES),
            "image_size": list(cfg.image_hw),  # (H, W)
            "depth_units": "m",
            "grafted": pol.grafted,
            "mode": mode,
            "frame_hash": frame_hash(frame) if frame else None,
            "num_steps": num_steps or cfg.num_steps,
            "seed": seed,
            "batch_sizes": list(self.batch_sizes),
        }
        self.batcher = Batcher(self.infer, self.batch_sizes[-1], batch_window_ms * 1e-3)
        self.stopping = False
        self.in_flight = 0  # valid requests queued, computing or being sent

    @staticmethod
    def spec_of(pol: policy.LoadedPolicy) -> wire.WireSpec:
        """What a request for this checkpoint must hold (cameras in order, image size, state dim)."""
        return wire.WireSpec(VIEW_NAMES, tuple(pol.host_cfg.image_hw), pol.host_cfg.state_dim)

    def warmup(self) -> None:
        """Compile (and run once) every batch size on a dummy frame of the right shapes."""
        h, w = self.spec.image_hw
        v = len(self.spec.cameras)
        K = np.array([[100.0, 0, (w - 1) / 2], [0, 100.0, (h - 1) / 2], [0, 0, 1]], np.float32)
        dummy = {
            "rgb": np.zeros((v, h, w, 3), np.uint8), "depth_m": np.ones((v, h, w), np.float32),
            "K": np.tile(K, (v, 1, 1)), "T_cam_to_world": np.tile(np.eye(4, dtype=np.float32), (v, 1, 1)),
            "state": np.zeros(self.spec.state_dim, np.float32), "instruction": "",
        }
        for size in self.batch_sizes:
            self.infer([dummy] * size, [0] * size)

    def infer(self, frames: list[dict], indices: list[int]) -> tuple[Float[np.ndarray, "n h a"], int]:
        """(world-unit chunks [n H A] of n frames, the compiled batch size they ran at)."""
        n = len(frames)
        size = next(s for s in self.batch_sizes if s >= n)
        pad = size - n  # repeats of the last frame fill a compiled shape; their rows are dropped
        raw = wire.stack_frames(list(frames) + [frames[-1]] * pad)
        keys = self.request_keys(list(indices) + [indices[-1]] * pad)
        actions, _ = self.act(raw, keys)
        return np.asarray(actions[:n], np.float32), size

    def request_keys(self, indices: Sequence[int]) -> UInt32[jax.Array, "n 2"]:
        """The sampling key of each request: fold_in(PRNGKey(seed), its index on its connection)."""
        return self._keys(jnp.asarray(indices, jnp.uint32))

    async def handler(self, ws) -> None:
        """One connection: metadata, then request -> chunk or error text, until the client closes."""
        try:
            await ws.send(wire.packb(self.metadata))
            prev_total_ms, index = None, 0
            async for message in ws:
                start = time.perf_counter()
                if self.stopping:
                    await ws.send("server stopping: request not served")
                    continue
                try:
                    frame = wire.parse_observation(wire.decode_message(message), self.spec)
                except ValueError as e:
                    await ws.send(f"bad request: {e}")  # text: openpi's client raises it; we keep serving
                    continue
                decode_ms = 1e3 * (time.perf_counter() - start)
                i, index = index, index + 1
                self.in_flight += 1
                try:
                    actions, timing = await self.batcher.submit(frame, i)
                    timing = {"decode_ms": decode_ms, **timing}
                    if prev_total_ms is not None:
                        timing["prev_total_ms"] = prev_total_ms  # openpi's: the previous one, send included
                    await ws.send(wire.packb({"actions": actions, "server_timing": timing}))
                except ConnectionClosed:
                    raise
                except Exception as e:  # noqa: BLE001 - that batch failed; this connection goes on
                    await ws.send(f"inference failed: {type(e).__name__}: {e}")
                finally:
                    self.in_flight -= 1
                prev_total_ms = 1e3 * (time.perf_counter() - start)
        except ConnectionClosed:
            pass

    async def serve(self, host: str, port: int, ready: Callable[[int], None] | None = None,
                    stop: asyncio.Event | None = None) -> None:
        """Serve until stop is set (or SIGTERM/SIGINT on the main thread); ready(port) once listening."""
        loop = asyncio.get_running_loop()
        stop = stop or asyncio.Event()
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, stop.set)
        batcher = asyncio.create_task(self.batcher.run())
        try:
            async with serve(self.handler, host, port, compression=None, max_size=MAX_MESSAGE,
                             process_request=_health_check) as server:
                if ready is not None:
                    ready(server.sockets[0].getsockname()[1])
                await stop.wait()
                # Stop listening (the asyncio server; websockets' own close() is left for the context's exit,
                # which closes every connection with 1001 and awaits the handlers): open ones get answers.
                server.server.close()
                self.stopping = True
                deadline = time.monotonic() + DRAIN_S
                while self.in_flight and time.monotonic() < deadline:
                    await asyncio.sleep(0.01)
            # Leaving the context closed every connection with 1001 (going away) and awaited the handlers.
        finally:
            batcher.cancel()
            self.batcher.pool.shutdown(wait=True)


def spawn(checkpoint: str, *args: str, env: Mapping[str, str] | None = None,
          cwd: str | None = None) -> tuple[subprocess.Popen, int]:
    """Start `python -m benchmarks.run.serve --checkpoint checkpoint --port 0 *args` and wait until it
    listens: (process, its port). Its output stays readable on process.stdout; stop it with SIGTERM."""
    cmd = [sys.executable, "-m", "benchmarks.run.serve", "--checkpoint", checkpoint, "--port", "0", *args]
    proc = subprocess.Popen(cmd, cwd=cwd, env=None if env is None else dict(env), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if line.startswith("serving "):
            return proc, int(line.rsplit(":", 1)[1])
    proc.wait()
    raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode} before listening:\n{''.join(lines[-20:])}")


def frame_hash(frame: Mapping[str, Any] | str) -> str:
    """sha256 of the checkpoint's frame params (canonical JSON): which calibration a run was fitted on."""
    frame = json.loads(frame) if isinstance(frame, str) else frame
    return hashlib.sha256(json.dumps(frame, sort_keys=True).encode()).hexdigest()


def _health_check(connection, request):
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None


@dataclasses.dataclass(frozen=True)
class ServeArgs:
    checkpoint: str  # a benchmarks.run.train run dir (holds checkpoints/)
    port: int = 8000  # 0: any free port (printed)
    mode: Literal["graft", "bank_off"] = "graft"  # an ungrafted checkpoint always serves its base
    host: str = "127.0.0.1"  # loopback; 0.0.0.0 serves the network (openpi's default)
    num_steps: int | None = None  # Euler steps; None: the host's default
    batch_sizes: tuple[int, ...] = (1, 2, 4, 8)  # compiled at start-up; the largest caps a batch
    batch_window_ms: float = 5.0  # how long a first queued request waits for others to batch with it
    seed: int = 0  # the n-th valid request of a connection samples with fold_in(PRNGKey(seed), n)


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(ServeArgs, args=argv, description=__doc__.splitlines()[0])
    server = PolicyServer(policy.load_policy(args.checkpoint), args.mode, num_steps=args.num_steps,
                          batch_sizes=args.batch_sizes, batch_window_ms=args.batch_window_ms, seed=args.seed)
    t0 = time.perf_counter()
    server.warmup()
    print(f"compiled batch sizes {list(server.batch_sizes)} in {time.perf_counter() - t0:.1f} s", flush=True)
    # Everything loaded and compiled so far lives as long as the server: out of the collector's reach, a
    # request's garbage collection scans only that request's objects, not the whole jax heap (p99, issue 40)
    gc.collect()
    gc.freeze()

    def ready(port: int) -> None:
        print(f"serving {args.checkpoint} ({server.mode}) on ws://{args.host}:{port}", flush=True)

    asyncio.run(server.serve(args.host, args.port, ready))
    print("stopped", flush=True)


if __name__ == "__main__":
    main()
