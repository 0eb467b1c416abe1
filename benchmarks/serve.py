"""Serve a trained checkpoint over openpi's websocket protocol, for the published `openpi-client`.

    python -m benchmarks.serve --checkpoint runs/demo_graft [--port 8000] [--mode graft|bank_off]
        [--host 127.0.0.1] [--batch-sizes 1 2 4 8] [--batch-window-ms 5] [--num-steps 10] [--seed 0]

    # robot / simulator side (pip install openpi-client):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    client = WebsocketClientPolicy(host="127.0.0.1", port=8000)
    chunk = client.infer(obs)["actions"]  # [horizon, 8] float32 world targets (layout: benchmarks/README.md)

The protocol is openpi's (openpi_client/websocket_client_policy.py, scripts/serve_policy.py): binary
msgpack with numpy arrays in openpi's msgpack_numpy encoding; on connect the server sends its metadata
(action horizon and dim, camera names and order, image size, grafted, mode, the frame params' hash);
then every request gets {"actions": float32 [H, A], "server_timing": {...}}, or a text message (str)
naming the bad field: openpi's client raises it as RuntimeError and the connection keeps serving.

- The observation is validated here (ValueError naming the field, before any jit), converted to the
  benchmark's frame layout and run through benchmarks.evaluate.make_actor: the same actor, frozen
  taps, banks and sampler (banks and sampler in one jit) as the batched evaluation.
- Every batch size in --batch-sizes is compiled at start-up; requests arriving within
  --batch-window-ms of the first queued one (up to the largest size) are stacked into one call,
  padded to the next compiled size, so no request ever compiles.
- Inference runs in one worker thread (jax calls serialised there); the event loop only decodes,
  validates, queues and sends, so one slow chunk never stalls other clients (openpi #717).
- Noise: request n (0-based, errors included) of a connection samples with the per-request key
  fold_in(PRNGKey(--seed), n), whatever batch it lands in: `hosts.pi05.flow.sample_actions` with
  one key per sample, so a chunk is reproducible in-process and does not depend on other clients.
- SIGTERM / SIGINT: stop accepting, finish queued chunks, close connections (1001), exit 0.
GET /healthz answers "OK" (openpi's health check). Binds loopback unless --host says otherwise.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import hashlib
import http
import json
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import jax
import msgpack
import numpy as np
from jaxtyping import Float, UInt8, UInt16, UInt32

from benchmarks import evaluate

# ---------------------------------------------------------------------------------------------- wire


def pack_array(obj: Any) -> Any:
    """openpi_client.msgpack_numpy.pack_array: arrays as {__ndarray__, data, dtype, shape} (no pickle)."""
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"Unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def unpack_array(obj: dict) -> Any:
    """The inverse of pack_array (openpi's unpack_array), refusing object/void/complex dtypes."""
    if b"__ndarray__" in obj or b"__npgeneric__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        if dtype.kind in ("V", "O", "c"):  # an object array from a buffer would be a pointer read
            raise ValueError(f"unsupported dtype {dtype}")
        if b"__ndarray__" in obj:
            return np.ndarray(buffer=obj[b"data"], dtype=dtype, shape=obj[b"shape"])
        return dtype.type(obj[b"data"])
    return obj


packb = functools.partial(msgpack.packb, default=pack_array)
unpackb = functools.partial(msgpack.unpackb, object_hook=unpack_array)


@dataclasses.dataclass(frozen=True)
class WireSpec:
    """What a request must hold: camera names in view order, image (H, W), state dim."""

    cameras: tuple[str, ...]
    image_hw: tuple[int, int]
    state_dim: int


def parse_observation(obs: Any, spec: WireSpec) -> dict[str, Any]:
    """A decoded request -> one frame of benchmarks.policy.to_batch's layout (no batch axis).

    Wire layout (benchmarks/README.md, "Serving"): images/depth/K/T_cam_to_world are maps from camera
    name to uint8 [H W 3] / float metres [H W] (0 = invalid pixel) / float [3 3] / float [4 4]; state
    float [state_dim]; prompt str. Other top-level keys are ignored (openpi clients send extras).
    Raises ValueError naming the field, what was expected and what came.
    """
    if not isinstance(obs, Mapping):
        raise ValueError(f"observation: expected a msgpack map, got {type(obs).__name__}")
    h, w = spec.image_hw
    rgb = _per_camera(obs, "images", spec.cameras, lambda f, x: _image(f, x, h, w))
    depth = _per_camera(obs, "depth", spec.cameras, lambda f, x: _depth_mm(f, x, h, w))
    K = _per_camera(obs, "K", spec.cameras, _pinhole)
    T = _per_camera(obs, "T_cam_to_world", spec.cameras, _rigid)
    state = _float(obs, "state", (spec.state_dim,), "(left_tcp_xyz, left_grip, right_tcp_xyz, right_grip)")
    prompt = obs.get("prompt")
    if not isinstance(prompt, str):
        raise ValueError(f"prompt: expected the instruction as a str, got {type(prompt).__name__}")
    return {"rgb": rgb, "depth_mm": depth, "K": K, "T_cam_to_world": T, "state": state, "instruction": prompt}


def stack_frames(frames: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Frames of parse_observation -> one raw batch for benchmarks.evaluate.make_actor."""
    raw = {k: np.stack([f[k] for f in frames]) for k in ("rgb", "depth_mm", "K", "T_cam_to_world", "state")}
    raw["instruction"] = [f["instruction"] for f in frames]
    return raw


def request_keys(seed: int, indices: Sequence[int]) -> UInt32[np.ndarray, "n 2"]:
    """The sampling key of each request: fold_in(PRNGKey(seed), its index on its connection)."""
    base = jax.random.PRNGKey(seed)
    return np.stack([np.asarray(jax.random.fold_in(base, int(i))) for i in indices])


# -------------------------------------------------------------------------------------------- server


@dataclasses.dataclass
class _Request:
    frame: dict[str, Any]
    index: int
    queued: float  # time.monotonic() when queued
    reply: asyncio.Future


class Batcher:
    """Collects requests for window_s after the first one queued (at most max(sizes)) into one call.

    infer(frames, indices) runs in one worker thread and returns (actions [n H A], padded batch size).
    """

    def __init__(self, infer: Callable[[list, list], tuple[np.ndarray, int]], max_batch: int,
                 window_s: float):
        self.infer, self.max_batch, self.window_s = infer, max_batch, window_s
        self.queue: asyncio.Queue[_Request] = asyncio.Queue()
        from concurrent.futures import ThreadPoolExecutor

        self.pool = ThreadPoolExecutor(1, thread_name_prefix="infer")  # one: jax calls stay serialised

    async def submit(self, frame: dict[str, Any], index: int) -> tuple[np.ndarray, dict[str, float]]:
        req = _Request(frame, index, time.monotonic(), asyncio.get_running_loop().create_future())
        await self.queue.put(req)
        return await req.reply

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self.queue.get()]
            if self.window_s > 0 and self.queue.qsize() < self.max_batch - 1:
                await asyncio.sleep(self.window_s)  # sleep, then drain: a timed-out get() could drop one
            while len(batch) < self.max_batch and not self.queue.empty():
                batch.append(self.queue.get_nowait())
            start = time.monotonic()
            try:
                actions, padded = await loop.run_in_executor(
                    self.pool, self.infer, [r.frame for r in batch], [r.index for r in batch]
                )
            except Exception as e:  # noqa: BLE001 - reported to each client, the server keeps serving
                for r in batch:
                    r.reply.set_exception(e)
                continue
            infer_ms = 1e3 * (time.monotonic() - start)
            for r, a in zip(batch, actions, strict=True):
                timing = {"queue_ms": 1e3 * (start - r.queued), "infer_ms": infer_ms,
                          "batch_size": len(batch), "padded_batch_size": padded}
                if not r.reply.done():  # its client may have gone
                    r.reply.set_result((a, timing))


class PolicyServer:
    """A loaded checkpoint behind openpi's websocket protocol (module docstring)."""

    def __init__(self, pol: evaluate.LoadedPolicy, mode: str, *, num_steps: int | None = None,
                 batch_sizes: Sequence[int] = (1, 2, 4, 8), batch_window_ms: float = 5.0, seed: int = 0):
        from benchmarks.sim.render import CAMERA_NAMES

        mode = mode if pol.grafted else "base"
        evaluate._check_mode(pol, mode)
        if not batch_sizes or any(not isinstance(s, int) or s < 1 for s in batch_sizes):
            raise ValueError(f"batch_sizes: expected positive ints, got {batch_sizes}")
        cfg = pol.host_cfg
        if cfg.num_views != len(CAMERA_NAMES):
            raise ValueError(f"checkpoint: {cfg.num_views} views, the wire layout names {CAMERA_NAMES}")
        self.pol, self.mode, self.seed = pol, mode, seed
        self.batch_sizes = tuple(sorted(set(batch_sizes)))
        self.spec = WireSpec(tuple(CAMERA_NAMES), tuple(cfg.image_hw), cfg.state_dim)
        self.act = evaluate.make_actor(pol, mode, num_steps)
        frame = pol.meta.get("frame")
        self.metadata = {
            "action_horizon": cfg.horizon,
            "action_dim": cfg.action_dim,
            "state_dim": cfg.state_dim,
            "camera_names": list(CAMERA_NAMES),
            "image_size": list(cfg.image_hw),  # (H, W)
            "grafted": pol.grafted,
            "mode": mode,
            "frame_hash": frame_hash(frame) if frame else None,
            "num_steps": num_steps or cfg.num_steps,
            "seed": seed,
            "batch_sizes": list(self.batch_sizes),
            "depth_units": "m",
        }
        self.batcher = Batcher(self.infer, self.batch_sizes[-1], batch_window_ms * 1e-3)

    def warmup(self, progress: bool = True) -> None:
        """Compile (and run once) every batch size on a dummy frame of the right shapes."""
        from tqdm.auto import tqdm

        h, w = self.spec.image_hw
        v = len(self.spec.cameras)
        K = np.array([[100.0, 0, (w - 1) / 2], [0, 100.0, (h - 1) / 2], [0, 0, 1]], np.float32)
        dummy = {
            "rgb": np.zeros((v, h, w, 3), np.uint8), "depth_mm": np.full((v, h, w), 1000, np.uint16),
            "K": np.tile(K, (v, 1, 1)), "T_cam_to_world": np.tile(np.eye(4, dtype=np.float32), (v, 1, 1)),
            "state": np.zeros(self.spec.state_dim, np.float32), "instruction": "",
        }
        for size in tqdm(self.batch_sizes, desc="compile batch sizes", disable=not progress):
            self.infer([dummy] * size, [0] * size)

    def infer(self, frames: list[dict], indices: list[int]) -> tuple[Float[np.ndarray, "n h a"], int]:
        """(world-unit chunks [n H A] of n frames, the compiled batch size they ran at)."""
        n = len(frames)
        size = next(s for s in self.batch_sizes if s >= n)
        pad = size - n  # repeats of the last frame: a compiled shape; their rows are dropped
        raw = stack_frames(list(frames) + [frames[-1]] * pad)
        actions, _ = self.act(raw, request_keys(self.seed, list(indices) + [indices[-1]] * pad))
        return np.asarray(actions[:n], np.float32), size

    async def handler(self, ws) -> None:
        """One connection: metadata, then request -> chunk or error string, until the client closes."""
        import websockets

        try:
            await ws.send(packb(self.metadata))
            prev_total_ms = None
            index = 0
            async for message in ws:
                start = time.monotonic()
                i, index = index, index + 1
                try:
                    frame = parse_observation(_decode(message), self.spec)
                except ValueError as e:
                    await ws.send(f"bad request: {e}")  # a str: openpi's client raises it, we keep serving
                    continue
                decode_ms = 1e3 * (time.monotonic() - start)
                try:
                    actions, timing = await self.batcher.submit(frame, i)
                except Exception as e:  # noqa: BLE001 - the batch failed; this connection goes on
                    await ws.send(f"inference failed: {type(e).__name__}: {e}")
                    continue
                timing = {"decode_ms": decode_ms, **timing}
                if prev_total_ms is not None:
                    timing["prev_total_ms"] = prev_total_ms  # openpi's: includes the previous reply's send
                await ws.send(packb({"actions": actions, "server_timing": timing}))
                prev_total_ms = 1e3 * (time.monotonic() - start)
        except websockets.ConnectionClosed:
            pass

    async def serve(self, host: str, port: int, ready: Callable[[int], None] | None = None) -> None:
        """Serve until SIGTERM/SIGINT; ready(port) once listening (port 0 picks a free one)."""
        from websockets.asyncio.server import serve

        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        batcher = asyncio.create_task(self.batcher.run())
        try:
            async with serve(self.handler, host, port, compression=None, max_size=MAX_MESSAGE,
                             process_request=_health_check) as server:
                bound = server.sockets[0].getsockname()[1]
                if ready is not None:
                    ready(bound)
                await stop.wait()
            # Leaving the context stopped accepting, closed every connection (1001) and waited for their
            # handlers, which wait for their queued chunks: the batcher runs until here.
        finally:
            batcher.cancel()
            self.batcher.pool.shutdown(wait=True)


MAX_MESSAGE = 2**26  # 64 MiB: 3 views of 224x224 RGB-D are 1 MB; openpi allows any size


def frame_hash(frame: Mapping[str, Any]) -> str:
    """sha256 of the checkpoint's frame params (canonical JSON): a client can check its calibration's run."""
    return hashlib.sha256(json.dumps(frame, sort_keys=True).encode()).hexdigest()


# ------------------------------------------------------------------------------------------- helpers


def _decode(message: bytes | str) -> Any:
    if isinstance(message, str):
        raise ValueError("malformed msgpack: expected a binary message, got text")
    try:
        return unpackb(message)
    except Exception as e:  # noqa: BLE001 - msgpack raises many types for bad bytes
        raise ValueError(f"malformed msgpack: {type(e).__name__}: {e}") from None


def _per_camera(obs: Mapping, field: str, cameras: tuple[str, ...], check) -> np.ndarray:
    views = obs.get(field)
    if not isinstance(views, Mapping):
        raise ValueError(f"{field}: expected a map from camera name ({', '.join(cameras)}) to an array, "
                         f"got {type(views).__name__}")
    for name in views:
        if name not in cameras:
            raise ValueError(f"{field}: unknown camera {name!r}; expected {', '.join(cameras)}")
    for name in cameras:
        if name not in views:
            raise ValueError(f"{field}: missing camera {name!r}; expected {', '.join(cameras)}")
    return np.stack([check(f"{field}/{name}", views[name]) for name in cameras])


def _array(field: str, x: Any) -> np.ndarray:
    if isinstance(x, np.ndarray):
        return x
    try:
        return np.asarray(x, np.float64)  # plain lists of numbers are fine for small fields
    except (TypeError, ValueError):
        raise ValueError(f"{field}: expected a numeric array, got {type(x).__name__}") from None


def _image(field: str, x: Any, h: int, w: int) -> UInt8[np.ndarray, "h w 3"]:
    a = _array(field, x)
    if a.dtype != np.uint8 or a.shape != (h, w, 3):
        raise ValueError(f"{field}: expected uint8 RGB of shape ({h}, {w}, 3), got {a.dtype} {a.shape}")
    return a


def _depth_mm(field: str, x: Any, h: int, w: int) -> UInt16[np.ndarray, "h w"]:
    """Metres -> the benchmark's uint16 millimetres (its precision; 0 stays 0 = invalid pixel)."""
    a = _array(field, x)
    if a.dtype.kind != "f" or a.shape != (h, w):
        raise ValueError(f"{field}: expected float metres of shape ({h}, {w}) (0 = invalid pixel), got "
                         f"{a.dtype} {a.shape}")
    with np.errstate(invalid="ignore"):
        counts = {"NaN": np.isnan(a), "infinite": np.isinf(a), "negative": a < 0,
                  "beyond 65.535 m": a > 65.535}
    bad = ", ".join(f"{int(m.sum())} {what}" for what, m in counts.items() if m.any())
    if bad:
        raise ValueError(f"{field}: {bad} pixels; expected finite metres in [0, 65.535], 0 for an invalid "
                         "pixel")
    return np.rint(a.astype(np.float64) * 1e3).astype(np.uint16)


def _float(obs: Mapping, field: str, shape: tuple[int, ...], what: str = "") -> np.ndarray:
    if field not in obs:
        raise ValueError(f"{field}: missing; expected float {list(shape)} {what}")
    a = _array(field, obs[field])
    if a.dtype.kind not in "fiu" or a.shape != shape or not np.all(np.isfinite(a)):
        raise ValueError(f"{field}: expected finite float {list(shape)} {what}, got {a.dtype} {a.shape}")
    return a.astype(np.float32)


def _pinhole(field: str, x: Any) -> Float[np.ndarray, "3 3"]:
    K = _float({field: x}, field, (3, 3), "pinhole intrinsics")
    if not (np.array_equal(K[2], [0, 0, 1]) and K[0, 0] > 0 and K[1, 1] > 0 and K[1, 0] == 0):
        raise ValueError(f"{field}: expected a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with "
                         f"fx, fy > 0, got {K.tolist()}")
    return K


def _rigid(field: str, x: Any) -> Float[np.ndarray, "4 4"]:
    T = _float({field: x}, field, (4, 4), "camera-to-world pose (OpenCV camera axes, metres)")
    R = T[:3, :3].astype(np.float64)
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > 1e-4 or np.linalg.det(R) <= 0 or not np.array_equal(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{field}: not rigid (max |R R^T - I| = {err:.3g}, det R = {np.linalg.det(R):.3g}, "
                         f"last row {T[3].tolist()}); expected a rotation and a translation, last row "
                         "[0, 0, 0, 1]")
    return T


def _health_check(connection, request):
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None


@dataclasses.dataclass(frozen=True)
class ServeArgs:
    checkpoint: str  # a benchmarks.train run dir (holds checkpoints/)
    port: int = 8000  # 0: any free port (printed)
    mode: Literal["graft", "bank_off"] = "graft"  # an ungrafted checkpoint always serves its base
    host: str = "127.0.0.1"  # loopback; 0.0.0.0 serves the network (openpi's default)
    num_steps: int | None = None  # Euler steps; None: the host's default
    batch_sizes: tuple[int, ...] = (1, 2, 4, 8)  # compiled at start-up; the largest caps a batch
    batch_window_ms: float = 5.0  # wait after a first queued request for others to batch with it
    seed: int = 0  # request n of a connection samples with fold_in(PRNGKey(seed), n)


def main() -> None:
    import tyro

    args = tyro.cli(ServeArgs)
    server = PolicyServer(evaluate.load_policy(args.checkpoint), args.mode, num_steps=args.num_steps,
                          batch_sizes=args.batch_sizes, batch_window_ms=args.batch_window_ms, seed=args.seed)
    server.warmup()

    def ready(port: int) -> None:
        print(f"serving {args.checkpoint} ({server.mode}) on ws://{args.host}:{port}", flush=True)

    asyncio.run(server.serve(args.host, args.port, ready))
    print("stopped", flush=True)
    sys.exit(0)


if __name__ == "__main__":
    main()
