"""benchmarks.run.serve on the tiny trained graft of tests/conftest.py: the openpi wire protocol, served
chunks equal to in-process sampling, batching of concurrent clients, every bad request answered, SIGTERM,
and a truncated checkpoint's refusal as the CLI's last line.

    PYTHONPATH=$PWD JAX_PLATFORMS=cpu python -m pytest -q tests/test_serve.py [-m slow]

The fast tests run the server in a thread of this process (its own event loop) and talk to it over
loopback with benchmarks.wire.Client. The slow ones start `python -m benchmarks.run.serve` and drive it from
another process: the full MJX episode uses the published openpi-client 0.1.2, installed with
`pip install --no-deps --target <tmp> openpi-client==0.1.2` (it pins numpy<2; its modules run on this
numpy 2) and put on that process's PYTHONPATH only; that route works here (2026-12-17: PyPI reachable,
no separate venv needed). Where PyPI cannot be reached the episode runs with
benchmarks.wire.Client instead (the same bytes: tests/test_serve.py::test_wire_bytes_match_openpi_client
checks them when the package is there) and the test says so in its output.
"""

import asyncio
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import policy, wire
from benchmarks.run import evaluate as E
from benchmarks.run import serve
from benchmarks.tasks import batched_env
from tests.test_train import synth_frames

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NUM_STEPS = 2
INSTRUCTION = "touch the centre of the top of the box with the left gripper"
TRACE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration")


class Compiles:
    """Counts jit traces and lowerings while on (a compile after start-up would show here)."""

    def __init__(self):
        self.on, self.count = False, 0
        jax.monitoring.register_event_duration_secs_listener(self._listen)

    def _listen(self, event, duration, **kwargs):
        if self.on and event in TRACE_EVENTS:
            self.count += 1


@pytest.fixture(scope="module")
def served(checkpoints):
    """A PolicyServer on the tiny graft in a background thread: (server, port, policy, compiles)."""
    _, _, graft = checkpoints
    pol = policy.load_policy(graft["run_dir"])
    # two compiled sizes (start-up compiles dominate this file): a batch of 2 or 3 requests is padded to 4
    server = serve.PolicyServer(pol, "graft", num_steps=NUM_STEPS, batch_sizes=(1, 4), batch_window_ms=50)
    server.warmup()
    compiles = Compiles()
    loop, stop, port, started = asyncio.new_event_loop(), None, [], threading.Event()

    def run():
        nonlocal stop
        asyncio.set_event_loop(loop)
        stop = asyncio.Event()
        loop.run_until_complete(server.serve("127.0.0.1", 0, lambda p: (port.append(p), started.set()), stop))

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert started.wait(60)
    yield server, port[0], pol, compiles
    loop.call_soon_threadsafe(stop.set)
    thread.join(60)


def requests(n: int = 3) -> list[dict]:
    f = synth_frames(n)
    return [wire.to_wire({k: f[k][i] for k in ("rgb", "depth_mm", "K", "T_cam_to_world", "state")},
                         INSTRUCTION) for i in range(n)]


_ACTORS: dict = {}


def in_process(pol, obs: dict, index: int, seed: int = 0) -> np.ndarray:
    """The chunk benchmarks.run.evaluate's actor gives for one request, with the server's key for it."""
    if id(pol) not in _ACTORS:  # one actor (one jit) per policy
        _ACTORS[id(pol)] = policy.make_actor(pol, "graft", NUM_STEPS)
    raw = wire.stack_frames([wire.parse_observation(obs, serve.PolicyServer.spec_of(pol))])
    key = jax.random.fold_in(jax.random.PRNGKey(seed), index)[None]
    return _ACTORS[id(pol)](raw, key)[0][0]


def test_wire_bytes_match_openpi_client(openpi_client_path):
    """benchmarks.wire packs to the bytes openpi_client.msgpack_numpy packs, and reads them back."""
    if openpi_client_path is None:
        pytest.skip("openpi-client could not be installed from PyPI")
    obs = requests(1)[0]
    code = ("import sys, numpy as np; from openpi_client import msgpack_numpy as m; "
            "sys.stdout.buffer.write(m.packb(m.unpackb(sys.stdin.buffer.read())))")
    env = dict(os.environ, PYTHONPATH=openpi_client_path)
    out = subprocess.run([sys.executable, "-c", code], input=wire.packb(obs), env=env, capture_output=True,
                         check=True).stdout
    assert out == wire.packb(obs) and len(out) > 3 * 72 * 96 * 4  # images and depth travel as raw bytes
    back = wire.unpackb(out)
    np.testing.assert_array_equal(back["depth"]["left_wrist"], obs["depth"]["left_wrist"])
    assert back["depth"]["left_wrist"].dtype == np.float32 and back["prompt"] == INSTRUCTION


def test_metadata_health_and_chunks_equal_in_process_sampling(served):
    server, port, pol, compiles = served
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as r:
        assert r.status == 200 and r.read() == b"OK\n"
    client = wire.Client("127.0.0.1", port)
    meta = client.metadata
    assert meta["action_horizon"] == 8 and meta["action_dim"] == 8 and meta["state_dim"] == 8
    assert meta["camera_names"] == ["overhead", "left_wrist", "right_wrist"]
    assert meta["image_size"] == [72, 96]
    assert meta["grafted"] is True and meta["mode"] == "graft" and meta["depth_units"] == "m"
    assert meta["frame_hash"] == serve.frame_hash(pol.meta["frame"]) and len(meta["frame_hash"]) == 64
    obs = requests(3)
    compiles.on = True
    replies = [client.infer(o) for o in obs]
    compiles.on = False
    client.close()
    assert compiles.count == 0  # every shape was compiled at start-up
    for i, (o, r) in enumerate(zip(obs, replies, strict=True)):
        assert r["actions"].dtype == np.float32 and r["actions"].shape == (8, 8)
        np.testing.assert_array_equal(r["actions"], in_process(pol, o, i))  # same actor, same key: bitwise
        t = r["server_timing"]
        assert t["batch_size"] == 1 and t["padded_batch_size"] == 1 and t["infer_ms"] > 0
        assert ("prev_total_ms" in t) == (i > 0)
    assert not np.array_equal(replies[0]["actions"], replies[1]["actions"])  # other frame, other key
    again = wire.Client("127.0.0.1", port)  # a new connection starts again at key 0
    np.testing.assert_array_equal(again.infer(obs[0])["actions"], replies[0]["actions"])
    again.close()


def test_concurrent_clients_are_batched_and_each_gets_its_own_chunk(served):
    server, port, pol, compiles = served
    obs, n_clients, n_requests = requests(4), 4, 3
    clients = [wire.Client("127.0.0.1", port) for _ in range(n_clients)]
    barrier, replies = threading.Barrier(n_clients), {}

    def drive(c):
        for i in range(n_requests):
            barrier.wait()  # all clients send at once: one batch
            replies[c, i] = clients[c].infer(obs[c])

    threads = [threading.Thread(target=drive, args=(c,)) for c in range(n_clients)]
    compiles.on = True
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    compiles.on = False
    for c in clients:
        c.close()
    assert len(replies) == n_clients * n_requests and compiles.count == 0
    sizes = [r["server_timing"]["batch_size"] for r in replies.values()]
    assert max(sizes) >= 2
    assert all(r["server_timing"]["padded_batch_size"] in (1, 4) for r in replies.values())
    for (c, i), r in replies.items():  # batched rows match one-request sampling to float32 rounding
        np.testing.assert_allclose(r["actions"], in_process(pol, obs[c], i), rtol=0, atol=1e-5)


def _bad(obs: dict, field: str, camera: str | None, value) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in obs.items()}
    if camera is None:
        out.pop(field) if value is KeyError else out.__setitem__(field, value)
    elif value is KeyError:
        out[field].pop(camera)
    else:
        out[field][camera] = value
    return out


def _nan_depth(d):
    d = d.copy()
    d[3, 5] = np.nan
    return d


def _scaled(T):
    T = T.copy()
    T[:3, :3] *= 1.1
    return T


BAD = {  # name: (how the good request is broken, what the error must say)
    "missing camera": (("images", "right_wrist", KeyError), "images: missing camera 'right_wrist'"),
    "unknown camera": (("depth", "cam_high", np.zeros((72, 96), np.float32)),
                       "depth: unknown camera 'cam_high'"),
    "wrong image size": (("images", "overhead", np.zeros((64, 96, 3), np.uint8)),
                         "images/overhead: expected uint8 RGB of shape (72, 96, 3), got uint8 (64, 96, 3)"),
    "float image": (("images", "overhead", np.zeros((72, 96, 3), np.float32)),
                    "images/overhead: expected uint8"),
    "NaN depth": (("depth", "left_wrist", _nan_depth), "depth/left_wrist: 1 NaN pixels"),
    "non-rigid T": (("T_cam_to_world", "left_wrist", _scaled), "T_cam_to_world/left_wrist: expected a rigid"),
    "not a pinhole K": (("K", "overhead", np.eye(3, dtype=np.float32) * 2), "K/overhead: expected pinhole"),
    "wrong state dim": (("state", None, np.zeros(7, np.float32)), "state: expected finite float [8]"),
    "missing prompt": (("prompt", None, KeyError), "prompt: expected the instruction as a str"),
}


def test_every_bad_request_gets_its_error_and_the_connection_keeps_serving(served):
    server, port, pol, _ = served
    good = requests(1)[0]
    client = wire.Client("127.0.0.1", port)
    for name, ((field, camera, change), message) in BAD.items():
        if callable(change) and not isinstance(change, type):
            change = change(good[field][camera])
        reply = client.send_raw(wire.packb(_bad(good, field, camera, change)))
        assert isinstance(reply, str) and reply.startswith("bad request: "), (name, reply)
        assert message in reply, (name, reply)
    for raw, message in [(b"\xc1\x00garbage", "malformed msgpack"),
                         ("hello", "expected a binary msgpack frame"),
                         (wire.packb([1, 2]), "observation: expected a msgpack map, got list"),
                         (wire.packb({"images": {"overhead": {b"__ndarray__": True, b"data": b"\x00" * 5,
                                                             b"dtype": "<f4", b"shape": [2]}}}),
                          "malformed msgpack")]:
        reply = client.send_raw(raw)
        assert isinstance(reply, str) and message in reply, reply
    r = client.infer(good)  # bad requests took no key: this is the connection's request 0
    np.testing.assert_array_equal(r["actions"], in_process(pol, good, 0))
    client.close()


def test_server_refuses_bad_settings(checkpoints):
    _, base, graft = checkpoints
    pol = policy.load_policy(graft["run_dir"])
    with pytest.raises(ValueError, match="batch_sizes: expected positive ints"):
        serve.PolicyServer(pol, "graft", batch_sizes=(0, 2))
    with pytest.raises(ValueError, match="mode"):
        serve.PolicyServer(pol, "sideways")
    base_server = serve.PolicyServer(policy.load_policy(base["run_dir"]), "graft")  # ungrafted: its base
    assert base_server.metadata["mode"] == "base" and base_server.metadata["grafted"] is False


def test_serve_cli_refusal_of_a_truncated_checkpoint_is_the_last_line(truncated_base_run):
    """python -m benchmarks.run.serve --checkpoint on a run with truncated array files: load_policy's refusal
    (before anything is compiled or listens) is the last line of stderr, no read of orbax's after it."""
    from tests.test_invariant import refused_last

    run = truncated_base_run
    refused_last(["benchmarks.run.serve", "--checkpoint", run, "--port", "0"], run, 0)


# ------------------------------------------------------------------------------ separate processes


@pytest.fixture(scope="session")
def openpi_client_path(tmp_path_factory):
    """Where `pip install --no-deps --target` put openpi-client 0.1.2, or None without PyPI."""
    target = tmp_path_factory.mktemp("openpi_client")
    done = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target),
                           "openpi-client==0.1.2"], capture_output=True, text=True, timeout=300)
    return str(target) if done.returncode == 0 else None


def start_server(run_dir: str, *extra: str) -> tuple[subprocess.Popen, int]:
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    return serve.spawn(run_dir, "--num-steps", str(NUM_STEPS), *extra, env=env, cwd=ROOT)


@pytest.mark.slow
def test_sigterm_answers_queued_requests_then_closes_and_exits_0(checkpoints):
    _, _, graft = checkpoints
    proc, port = start_server(graft["run_dir"], "--batch-sizes", "1")
    client = wire.Client("127.0.0.1", port)
    first = client.infer(requests(1)[0])["actions"]
    client._ws.send(wire.packb(requests(1)[0]))  # queued or computing when the signal comes
    time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    second = wire.unpackb(client._ws.recv(timeout=60))["actions"]
    from websockets.exceptions import ConnectionClosed

    with pytest.raises(ConnectionClosed) as closed:
        client._ws.recv(timeout=60)
    assert closed.value.rcvd.code == 1001  # going away
    assert proc.wait(60) == 0 and "stopped" in proc.stdout.read()
    assert second.shape == first.shape == (8, 8) and not np.array_equal(first, second)  # keys 0 and 1


@pytest.mark.slow
def test_openpi_client_drives_a_full_episode_equal_to_in_process_sampling(checkpoints, openpi_client_path,
                                                                          tmp_path):
    """openpi-client in its own process runs touch_top (clean, first committed seed) through the CLI server
    for a whole episode; the same episode rolled out here with the evaluation's actor and the server's
    keys sees the same observations and gets bitwise the same chunks."""
    _, _, graft = checkpoints
    proc, port = start_server(graft["run_dir"])
    seed = E.load_seeds("touch_top", "clean")[0]
    kind = "openpi" if openpi_client_path else "wire"
    if kind == "wire":
        print("PyPI unreachable: the episode runs with benchmarks.wire.Client (same bytes)")
    out = tmp_path / "episode.npz"
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([ROOT] + ([openpi_client_path] if openpi_client_path else [])))
    try:
        cmd = [sys.executable, "-m", "benchmarks.run.serve_client", "--port", str(port), "--task",
               "touch_top", "--seed", str(seed), "--n-exec", "4", "--client", kind, "--out", str(out)]
        subprocess.run(cmd, cwd=ROOT, env=env, check=True, capture_output=True, timeout=600)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    ep = np.load(out)
    pol = policy.load_policy(graft["run_dir"])
    act = policy.make_actor(pol, "graft", NUM_STEPS)
    sim = batched_env("touch_top", "clean", (72, 96))
    envx, state = sim.env, sim.reset(jax.random.PRNGKey(seed)[None])
    n_chunks = -(-envx.episode_steps // 4)
    assert len(ep["chunks"]) == (n_chunks if not ep["success"] else len(ep["chunks"])) and n_chunks == 13
    for c, chunk in enumerate(ep["chunks"]):
        raw = {k: np.asarray(v) for k, v in sim.observe(state).items()}
        for k in ("rgb", "depth_mm", "K", "T_cam_to_world", "state"):
            np.testing.assert_array_equal(ep[k][c], raw[k][0])
        raw["instruction"] = [envx.instruction]
        want = act(raw, jax.random.fold_in(jax.random.PRNGKey(0), c)[None])[0]
        np.testing.assert_array_equal(chunk, want[0])
        state = sim.execute(state, jnp.asarray(want), 4)
    assert bool(np.asarray(state.success)[0]) == bool(ep["success"])
