"""Round-trip latency and throughput of benchmarks.run.serve against the number of concurrent clients.

    python -m benchmarks.perf.serve_latency --quick     # the 2-core CPU: the shipped mini base, ~10 min
    python -m benchmarks.perf.serve_latency --checkpoint runs/x --clients 1 4 16 --requests 20

The server runs as its own process (`python -m benchmarks.run.serve`, every batch size compiled before it
listens); each client is a thread of this process with its own connection (benchmarks.wire.Client,
openpi's bytes), sending one observation after another (closed loop) after one warm-up request. Per
request: the round trip the client sees (pack + send + wait + unpack), split into serialisation
(client pack + client unpack + the server's decode and validation), queueing (the server's wait for
its batch, batching window included), inference (the batch's actor call, timed on the server's worker
thread) and the rest (transport, reply packing, event-loop scheduling, the hops to and from that
thread). p50 / p99 of each and requests/s per concurrency; JSON under benchmarks/results/ with the
command, device, versions and date. The observation is synthetic but of
the checkpoint's real layout and size (3 views of RGB + metric depth, K, rigid T, state, prompt).

Once the server has stopped (one process on the device at a time: a GPU process preallocates most of its
memory), the same chunk runs in this process (--in-process-requests, 0: skipped): the server's own infer
(stack, keys, the actor, the copy back) at batch 1 on the same observation, no socket, no queue.
`p99_over_in_process` is the round trip's p99 at 1 client over that in-process p50 (issue 40's serving
target: <= 1.2 on the GPU); `p99_over_in_process_p99` the same p99 over the in-process p99 (tail to tail).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import signal
import sys
import threading
import time
from pathlib import Path

import jax
import numpy as np
import tyro
import websockets

from benchmarks import policy, wire
from benchmarks.run import serve

PARTS = ("round_trip", "serialisation", "queueing", "inference", "other")


@dataclasses.dataclass(frozen=True)
class ServeLatencyArgs:
    checkpoint: str = "benchmarks/assets/pi05_mini_base"  # a benchmarks.run.train run dir
    clients: tuple[int, ...] = (1, 4, 16)
    requests: int = 20  # per client, after one warm-up request
    num_steps: int = 10  # Euler steps per chunk
    batch_sizes: tuple[int, ...] = (1, 2, 4, 8, 16)
    batch_window_ms: float = 5.0
    in_process_requests: int = 20  # timed in-process chunks at batch 1 after the server stops; 0: none
    quick: bool = False
    """batch sizes 1, 4, 16 and 10 / 5 / 3 requests per client at 1 / 4 / 16 clients, for the CPU"""
    out: str | None = None
    """JSON path (default benchmarks/results/serve_latency_<checkpoint name>_<device>.json)"""


def observation(meta: dict, seed: int = 0) -> dict:
    """A request of the server's layout: random RGB, depth 0.5-0.9 m, a centred pinhole K, rigid T."""
    r = np.random.default_rng(seed)
    h, w = meta["image_size"]
    K = np.array([[0.9 * h, 0, (w - 1) / 2], [0, 0.9 * h, (h - 1) / 2], [0, 0, 1]], np.float32)
    T = np.eye(4, dtype=np.float32)
    T[2, 3] = 0.9
    cams = meta["camera_names"]
    return {
        "images": {c: r.integers(0, 255, (h, w, 3), dtype=np.uint8) for c in cams},
        "depth": {c: r.uniform(0.5, 0.9, (h, w)).astype(np.float32) for c in cams},
        "K": dict.fromkeys(cams, K),
        "T_cam_to_world": dict.fromkeys(cams, T),
        "state": r.normal(size=meta["state_dim"]).astype(np.float32),
        "prompt": "touch the centre of the top of the box with the left gripper",
    }


def run_clients(port: int, n_clients: int, n_requests: int) -> tuple[list[dict], float]:
    """(one record per timed request, wall seconds of the timed phase) for n_clients closed loops."""
    clients = [wire.Client("127.0.0.1", port, timeout_s=600) for _ in range(n_clients)]
    obs = [observation(clients[0].metadata, seed=i) for i in range(n_clients)]
    for c, o in zip(clients, obs, strict=True):
        c.infer(o)  # warm-up: the first send on a connection
    records: list[dict] = []
    barrier = threading.Barrier(n_clients + 1)

    def loop(i: int) -> None:
        barrier.wait()
        for _ in range(n_requests):
            reply = clients[i].infer(obs[i])
            records.append(_split(clients[i].last_timing, reply["server_timing"]))

    threads = [threading.Thread(target=loop, args=(i,)) for i in range(n_clients)]
    for t in threads:
        t.start()
    barrier.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    for c in clients:
        c.close()
    return records, wall


def _split(client: dict, server: dict) -> dict:
    """One request's round trip (ms) and its parts; other = round trip - the three measured parts."""
    total = client["pack_ms"] + client["round_trip_ms"] + client["unpack_ms"]
    ser = client["pack_ms"] + client["unpack_ms"] + server["decode_ms"]
    rec = {"round_trip": total, "serialisation": ser, "queueing": server["queue_ms"],
           "inference": server["infer_ms"]}
    rec["other"] = total - ser - server["queue_ms"] - server["infer_ms"]
    rec["batch_size"] = server["batch_size"]
    return rec


def in_process(checkpoint: str, num_steps: int, n_requests: int) -> dict:
    """p50 / p99 (ms) of the server's infer at batch 1 called in this process, after one compiling call."""
    if n_requests < 1:
        raise ValueError(f"in_process_requests: expected >= 1 here, got {n_requests}")
    server = serve.PolicyServer(policy.load_policy(checkpoint), num_steps=num_steps, batch_sizes=(1,))
    # the bytes a client sends, decoded and validated as the server does: the same frame it infers on
    frame = wire.parse_observation(wire.decode_message(wire.packb(observation(server.metadata))), server.spec)
    server.infer([frame], [0])  # compile
    ms = []
    for i in range(n_requests):
        t0 = time.perf_counter()
        server.infer([frame], [i + 1])
        ms.append(1e3 * (time.perf_counter() - t0))
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "requests": n_requests}


def summarise(records: list[dict], wall: float) -> dict:
    row = {p: {"p50_ms": float(np.percentile([r[p] for r in records], 50)),
               "p99_ms": float(np.percentile([r[p] for r in records], 99))} for p in PARTS}
    row["requests"] = len(records)
    row["requests_per_s"] = len(records) / wall
    row["mean_batch_size"] = float(np.mean([r["batch_size"] for r in records]))
    return row


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(ServeLatencyArgs, args=argv, description=__doc__.splitlines()[0])
    if args.in_process_requests < 0:
        raise ValueError(f"in_process_requests: expected >= 0, got {args.in_process_requests}")
    if not args.clients or min(args.clients) < 1:
        raise ValueError(f"clients: expected positive ints, got {args.clients}")
    sizes = (1, 4, 16) if args.quick else args.batch_sizes
    per_client = {1: 10, 4: 5, 16: 3} if args.quick else {}
    t0 = time.perf_counter()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")]))
    proc, port = serve.spawn(args.checkpoint, "--num-steps", str(args.num_steps), "--batch-window-ms",
                             str(args.batch_window_ms), "--batch-sizes", *map(str, sizes), env=env)
    startup_s = time.perf_counter() - t0
    rows, metadata = {}, None
    try:
        for n in args.clients:
            records, wall = run_clients(port, n, per_client.get(n, args.requests))
            rows[str(n)] = summarise(records, wall)
        probe = wire.Client("127.0.0.1", port)
        metadata = probe.metadata
        probe.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(120)
    dev = jax.devices()[0]  # here, not before: the server has let go of the device
    report = {
        "command": "python -m benchmarks.perf.serve_latency "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "checkpoint": args.checkpoint,
        "server": {k: metadata[k] for k in ("mode", "grafted", "num_steps", "batch_sizes", "action_horizon")},
        "batch_window_ms": args.batch_window_ms,
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')} ({os.cpu_count()} CPUs)",
        "versions": {"jax": jax.__version__, "numpy": np.__version__, "websockets": websockets.__version__,
                     "python": platform.python_version()},
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "load_average_1min": os.getloadavg()[0],  # CPU runs on the shared machine are contended
        "startup_seconds": startup_s,  # load + compile every batch size, until the server listens
        "concurrency": rows,
        "in_process": None,  # the server's infer at batch 1 in this process (module docstring)
        "p99_over_in_process": None,
        "p99_over_in_process_p99": None,
    }
    name = Path(args.checkpoint.rstrip("/")).name
    out = Path(args.out or f"benchmarks/results/serve_latency_{name}_{dev.platform}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))  # now and again below: a run cut off keeps the served part
    if args.in_process_requests:
        local = report["in_process"] = in_process(args.checkpoint, args.num_steps, args.in_process_requests)
        if "1" in rows:
            report["p99_over_in_process"] = rows["1"]["round_trip"]["p99_ms"] / local["p50_ms"]
            report["p99_over_in_process_p99"] = rows["1"]["round_trip"]["p99_ms"] / local["p99_ms"]
        out.write_text(json.dumps(report, indent=2))
    _print(report)
    print(f"wrote {out}")
    return report


def _print(report: dict) -> None:
    print(f"{report['checkpoint']} ({report['server']['mode']}, {report['server']['num_steps']} steps), "
          f"{report['device']}, load {report['load_average_1min']:.1f}")
    head = "| clients | req/s | mean batch | " + " | ".join(f"{p} p50 / p99 ms" for p in PARTS) + " |"
    print(head)
    print("|" + "---|" * (3 + len(PARTS)))
    for n, row in report["concurrency"].items():
        parts = " | ".join(f"{row[p]['p50_ms']:.1f} / {row[p]['p99_ms']:.1f}" for p in PARTS)
        print(f"| {n} | {row['requests_per_s']:.2f} | {row['mean_batch_size']:.1f} | {parts} |")
    if report["in_process"]:
        ip = report["in_process"]
        ratio = report["p99_over_in_process"]
        print(f"in process, batch 1: p50 {ip['p50_ms']:.1f} / p99 {ip['p99_ms']:.1f} ms"
              + (f"; round trip p99 at 1 client / in-process p50: {ratio:.3f}, / in-process p99: "
                 f"{report['p99_over_in_process_p99']:.3f}" if ratio else ""))


if __name__ == "__main__":
    main()
