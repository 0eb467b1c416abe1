"""openpi's wire format and this project's observation layout on it (the server is benchmarks.run.serve).

    from benchmarks.wire import Client, to_wire
    client = Client("127.0.0.1", 8000)                 # or openpi_client's WebsocketClientPolicy: same bytes
    chunk = client.infer(to_wire(frame, instruction))["actions"]   # [horizon, 8] float32 world targets

Frames are binary msgpack; numpy arrays and scalars travel as openpi_client.msgpack_numpy encodes them:
{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": shape} and {b"__npgeneric__":
True, b"data": item, b"dtype": dtype.str}; object, void and complex dtypes are refused. The layout of a
request (one table in benchmarks/README.md, "Serving"): maps from camera name (graft_jax.contract.VIEW_NAMES)
to RGB, metric depth, K and T_cam_to_world, plus state and prompt. parse_observation validates it and
names the bad field; Client is a small synchronous client with openpi's WebsocketClientPolicy behaviour
(metadata on connect; a text reply is an error, raised as RuntimeError), timing its own (de)serialisation.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Mapping, Sequence
from typing import Any

import msgpack
import numpy as np
from jaxtyping import Float, UInt8

from graft_jax import geometry
from graft_jax.contract import VIEW_NAMES, depth_m_to_mm, depth_mm_to_m

_REFUSED_KINDS = ("V", "O", "c")  # void, object, complex: no raw-byte round trip (an object is a pointer)


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in _REFUSED_KINDS:
        raise ValueError(f"array: unsupported dtype {obj.dtype}; expected bool, int, uint or float")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _decode(obj: dict) -> Any:
    is_array, is_scalar = b"__ndarray__" in obj, b"__npgeneric__" in obj
    if not (is_array or is_scalar):
        return obj
    dtype = np.dtype(obj[b"dtype"])
    if dtype.kind in _REFUSED_KINDS:
        raise ValueError(f"array: unsupported dtype {dtype}; expected bool, int, uint or float")
    if is_scalar:
        return dtype.type(obj[b"data"])
    # A view of the received bytes (read-only), as openpi's unpack_array; a wrong byte count raises here.
    return np.ndarray(buffer=obj[b"data"], dtype=dtype, shape=tuple(obj[b"shape"]))


packb = functools.partial(msgpack.packb, default=_encode)
unpackb = functools.partial(msgpack.unpackb, object_hook=_decode)


def decode_message(message: bytes | str) -> Any:
    """A received websocket message -> the decoded object; ValueError for text or bytes msgpack refuses."""
    if isinstance(message, str):
        raise ValueError("message: expected a binary msgpack frame, got text")
    try:
        return unpackb(message)
    except Exception as e:  # noqa: BLE001 - msgpack and numpy raise many types for bad bytes
        raise ValueError(f"message: malformed msgpack ({type(e).__name__}: {e})") from None


# ------------------------------------------------------------------------------ observation layout


@dataclasses.dataclass(frozen=True)
class WireSpec:
    """What a request must hold: camera names in view order, image (H, W), state dim."""

    cameras: tuple[str, ...]
    image_hw: tuple[int, int]
    state_dim: int


def parse_observation(obs: Any, spec: WireSpec) -> dict[str, Any]:
    """A decoded request -> one frame (no batch axis): rgb [v h w 3] uint8, depth_m [v h w] float32,
    K [v 3 3], T_cam_to_world [v 4 4], state [state_dim] float32, instruction str.

    Refuses, with a ValueError naming the field and what was expected: a request that is not a map, a
    missing or unknown camera, a wrong image size or dtype, NaN/inf/negative depth, a K that is not a
    pinhole matrix of this image, a T that is not rigid, a wrong state dim, a prompt that is not a str.
    Other top-level keys are ignored (openpi clients may send extras).
    """
    if not isinstance(obs, Mapping):
        raise ValueError(f"observation: expected a msgpack map, got {type(obs).__name__}")
    h, w = spec.image_hw
    prompt = obs.get("prompt")
    if not isinstance(prompt, str):
        raise ValueError(f"prompt: expected the instruction as a str, got {type(prompt).__name__}")
    return {
        "rgb": _per_camera(obs, "images", spec.cameras, lambda f, x: _rgb(f, x, h, w)),
        "depth_m": _per_camera(obs, "depth", spec.cameras, lambda f, x: _depth(f, x, h, w)),
        "K": _per_camera(obs, "K", spec.cameras, lambda f, x: _intrinsics(f, x, (h, w))),
        "T_cam_to_world": _per_camera(obs, "T_cam_to_world", spec.cameras, _pose),
        "state": _finite(obs.get("state"), "state", (spec.state_dim,), "proprioception, see the README"),
        "instruction": prompt,
    }


def stack_frames(frames: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Frames of parse_observation -> one raw batch of benchmarks.policy.to_batch's layout (depth in mm)."""
    raw = {k: np.stack([f[k] for f in frames]) for k in ("rgb", "K", "T_cam_to_world", "state")}
    raw["depth_mm"] = np.asarray(depth_m_to_mm(np.stack([f["depth_m"] for f in frames])))
    raw["instruction"] = [f["instruction"] for f in frames]
    return raw


def to_wire(frame: Mapping[str, np.ndarray], instruction: str,
            cameras: Sequence[str] = VIEW_NAMES) -> dict[str, Any]:
    """One env observation (benchmarks.sim.observe, unbatched, views in VIEW_NAMES order) -> a request."""
    rgb, depth = np.asarray(frame["rgb"]), depth_mm_to_m(np.asarray(frame["depth_mm"]))
    K, T = np.asarray(frame["K"], np.float32), np.asarray(frame["T_cam_to_world"], np.float32)
    return {
        "images": {c: rgb[i] for i, c in enumerate(cameras)},
        "depth": {c: depth[i] for i, c in enumerate(cameras)},
        "K": {c: K[i] for i, c in enumerate(cameras)},
        "T_cam_to_world": {c: T[i] for i, c in enumerate(cameras)},
        "state": np.asarray(frame["state"], np.float32),
        "prompt": instruction,
    }


def _per_camera(obs: Mapping, field: str, cameras: tuple[str, ...], check) -> np.ndarray:
    views = obs.get(field)
    expected = f"expected a map from camera name ({', '.join(cameras)}) to an array"
    if not isinstance(views, Mapping):
        raise ValueError(f"{field}: {expected}, got {type(views).__name__}")
    for name in cameras:
        if name not in views:
            raise ValueError(f"{field}: missing camera {name!r}; {expected}")
    for name in views:
        if name not in cameras:
            raise ValueError(f"{field}: unknown camera {name!r}; {expected}")
    return np.stack([check(f"{field}/{name}", views[name]) for name in cameras])


def _array(x: Any, field: str) -> np.ndarray:
    if isinstance(x, np.ndarray):
        return x
    try:  # plain nested lists of numbers are fine for the small fields
        a = np.asarray(x)
    except (TypeError, ValueError):
        a = None
    if a is None or a.dtype.kind not in "biuf":
        raise ValueError(f"{field}: expected a numeric array, got {type(x).__name__}")
    return a


def _rgb(field: str, x: Any, h: int, w: int) -> UInt8[np.ndarray, "h w 3"]:
    a = _array(x, field)
    if a.dtype != np.uint8 or a.shape != (h, w, 3):
        raise ValueError(f"{field}: expected uint8 RGB of shape ({h}, {w}, 3), got {a.dtype} {a.shape}")
    return a


def _depth(field: str, x: Any, h: int, w: int) -> Float[np.ndarray, "h w"]:
    """Metres; 0 (and beyond contract.MAX_DEPTH) is an invalid pixel, NaN/inf/negative a bad request."""
    a = _array(x, field)
    if a.dtype.kind != "f" or a.shape != (h, w):
        raise ValueError(f"{field}: expected float metres of shape ({h}, {w}) (0 = invalid pixel), "
                         f"got {a.dtype} {a.shape}")
    bad = {"NaN": np.isnan(a), "infinite": np.isinf(a), "negative": a < 0}
    found = ", ".join(f"{int(m.sum())} {what}" for what, m in bad.items() if m.any())
    if found:
        raise ValueError(f"{field}: {found} pixels; expected finite metres >= 0 (0 = invalid pixel)")
    return a.astype(np.float32)


def _finite(x: Any, field: str, shape: tuple[int, ...], what: str) -> Float[np.ndarray, "..."]:
    if x is None:
        raise ValueError(f"{field}: missing; expected float {list(shape)} ({what})")
    a = _array(x, field)
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ValueError(f"{field}: expected finite float {list(shape)} ({what}), got {a.dtype} {a.shape}"
                         + ("" if a.shape != shape else " with NaN/inf"))
    return a.astype(np.float32)


def _intrinsics(field: str, x: Any, image_hw: tuple[int, int]) -> Float[np.ndarray, "3 3"]:
    K = _finite(x, field, (3, 3), "pinhole intrinsics of this camera's image")
    geometry.check_intrinsics(K.astype(np.float64), image_hw, name=field)
    return K


def _pose(field: str, x: Any) -> Float[np.ndarray, "4 4"]:
    T = _finite(x, field, (4, 4), "camera-to-world pose, OpenCV camera axes, metres")
    geometry.check_rigid(T.astype(np.float64), name=field)
    return T


# ------------------------------------------------------------------------------------------ client


class Client:
    """openpi's WebsocketClientPolicy on this wire format (metadata on connect, RuntimeError on a text
    reply), plus last_timing: its own pack and unpack times and the round trip, in ms."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8000, timeout_s: float = 60.0):
        from websockets.sync.client import connect

        self._ws = connect(f"ws://{host}:{port}", compression=None, max_size=None, open_timeout=timeout_s)
        self.timeout_s = timeout_s
        self.metadata = unpackb(self._ws.recv(timeout=timeout_s))
        self.last_timing: dict[str, float] = {}

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        t0 = time.perf_counter()
        data = packb(obs)
        t1 = time.perf_counter()
        self._ws.send(data)
        reply = self._ws.recv(timeout=self.timeout_s)
        t2 = time.perf_counter()
        if isinstance(reply, str):
            raise RuntimeError(f"Error in inference server:\n{reply}")
        out = unpackb(reply)
        t3 = time.perf_counter()
        self.last_timing = {"pack_ms": 1e3 * (t1 - t0), "round_trip_ms": 1e3 * (t2 - t1),
                            "unpack_ms": 1e3 * (t3 - t2)}
        return out

    def send_raw(self, data: bytes | str) -> Any:
        """Send any frame as it is (tests of bad requests); the reply, decoded unless it is text."""
        self._ws.send(data)
        reply = self._ws.recv(timeout=self.timeout_s)
        return reply if isinstance(reply, str) else unpackb(reply)

    def close(self) -> None:
        self._ws.close()
