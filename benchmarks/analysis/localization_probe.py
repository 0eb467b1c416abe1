"""Can the host's image encoder, trained from scratch, place a task's target from its views, and how
does that scale with the number of demonstrated scenes?

    python -m benchmarks.analysis.localization_probe [--task touch_top] [--config clean] [--episodes 64 256]

A data-recipe check for the shipped base (benchmarks.run.base_asset), cheaper than training the policy:
the pi05_mini image encoder (hosts.pi05 ImageEncoder, the same sizes, fresh weights) on the three views,
max-pooled over patches per view, then a linear head, regresses the episode's final left-arm target
(for touch_top: the top of the box) from every frame of the first `episodes` demonstrations of the
suite's data (benchmarks.run.base_asset collects them). Every 5th episode is held out; the error is the
mean 3-D distance (cm) on the held-out frames, beside the predictor of the training mean. A gap between
the training and held-out errors that shrinks with more episodes means the scenes, not the steps, are
what the encoder lacks. JSON: benchmarks/results/localization_probe_<task>_<config>.json.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from benchmarks import policy
from benchmarks.data import loader as reader
from benchmarks.data.fileio import write_json
from hosts.pi05 import ImageEncoder

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@dataclasses.dataclass(frozen=True)
class ProbeArgs:
    task: str = "touch_top"
    config: str = "clean"
    root: str = "data/suite"
    episodes: tuple[int, ...] = (64, 256)  # the first N demonstrations (by seed) of each run
    steps: int = 600
    batch: int = 32
    lr: float = 1e-3
    host: str = "pi05_mini_base"  # whose image encoder sizes are probed
    seed: int = 0
    out: str | None = None


def load(root: str, task: str, config: str, episodes: int):
    """(rgb [n v h w 3] uint8, target [n 3], episode seed [n]) of the first `episodes` demonstrations."""
    fr = reader.load_frames(os.path.join(root, task, config), horizon=1)
    seeds = np.unique(fr["episode_seed"])[:episodes]
    if len(seeds) < episodes:
        raise ValueError(f"episodes: {episodes} asked, {len(seeds)} collected under {root}/{task}/{config}")
    keep = np.isin(fr["episode_seed"], seeds)
    rgb, seed, action = fr["rgb"][keep], fr["episode_seed"][keep], fr["actions"][keep, 0, :3]
    last = {s: i for i, s in enumerate(seed)}  # frames are in episode order: the last one is the target
    return rgb, np.stack([action[last[s]] for s in seed]).astype(np.float32), seed


def probe(a: ProbeArgs, episodes: int) -> dict:
    rgb, target, seed = load(a.root, a.task, a.config, episodes)
    test = np.isin(seed, np.unique(seed)[::5])
    tr, te = np.nonzero(~test)[0], np.nonzero(test)[0]
    mu, sd = target[tr].mean(0), target[tr].std(0) + 1e-6
    cfg = policy.host_config(a.host)

    class Probe(nnx.Module):
        def __init__(self, rngs):
            self.encoder = ImageEncoder(cfg.image, cfg.image_hw, cfg.trunk.width, rngs=rngs)
            self.head = nnx.Linear(cfg.trunk.width * cfg.num_views, 3, rngs=rngs)

        def __call__(self, images):  # max over patches keeps where a feature fires (a mean would not)
            tokens = self.encoder(images)
            return self.head(tokens.max(axis=2).reshape(images.shape[0], -1))

    model = Probe(nnx.Rngs(a.seed))
    opt = nnx.Optimizer(model, optax.adamw(a.lr), wrt=nnx.Param)

    @nnx.jit
    def step(model, opt, x, y):
        loss, grad = nnx.value_and_grad(lambda m: jnp.mean((m(x) - y) ** 2))(model)
        opt.update(model, grad)
        return loss

    predict = nnx.jit(lambda m, x: m(x))
    images = lambda idx: jnp.asarray(rgb[idx], jnp.float32) / 127.5 - 1.0  # noqa: E731

    def error_cm(idx):
        chunks = [idx[i:i + 64] for i in range(0, len(idx), 64)]
        pred = np.concatenate([np.asarray(predict(model, images(c))) for c in chunks])
        return float(np.linalg.norm(pred * sd + mu - target[idx], axis=-1).mean() * 100)

    rng, t0, curve = np.random.default_rng(a.seed), time.perf_counter(), []
    for s in range(a.steps):
        b = rng.choice(tr, a.batch)
        loss = step(model, opt, images(b), jnp.asarray((target[b] - mu) / sd))
        if (s + 1) % 100 == 0 or s + 1 == a.steps:
            curve.append({"step": s + 1, "loss": round(float(loss), 4), "heldout_cm": round(error_cm(te), 2)})
            print(f"{episodes} episodes, step {s + 1}: {curve[-1]}", flush=True)
    mean_cm = float(np.linalg.norm(mu - target[te], axis=-1).mean() * 100)
    return {"episodes": episodes, "frames_train": int(len(tr)), "frames_heldout": int(len(te)),
            "target_std_cm": [round(float(x) * 100, 2) for x in sd],
            "mean_predictor_heldout_cm": round(mean_cm, 2),
            "train_cm": round(error_cm(tr[:: max(len(tr) // 1000, 1)]), 2),  # <= ~1000 training frames
            "heldout_cm": curve[-1]["heldout_cm"], "curve": curve,
            "wall_s": round(time.perf_counter() - t0, 1)}


def main(a: ProbeArgs) -> dict:
    runs = [probe(a, n) for n in a.episodes]
    rec = {"command": "python -m benchmarks.analysis.localization_probe " + " ".join(sys.argv[1:]),
           "args": dataclasses.asdict(a),
           "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
           "device": f"{platform.node() or 'host'}: {os.cpu_count()} CPUs, {jax.devices()[0].device_kind}",
           "versions": {"python": platform.python_version(), "jax": jax.__version__},
           "runs": runs}
    host = "" if a.host == ProbeArgs.host else f"_{a.host}"  # the default host keeps its original file
    name = f"localization_probe_{a.task}_{a.config}{host}.json"
    out = a.out or os.path.join(ROOT, "benchmarks", "results", name)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    write_json(out, rec)
    print("| episodes | train frames | train cm | held-out cm | mean predictor cm |\n|---|---|---|---|---|")
    for r in runs:
        print(f"| {r['episodes']} | {r['frames_train']} | {r['train_cm']} | {r['heldout_cm']} | "
              f"{r['mean_predictor_heldout_cm']} |")
    print(f"wrote {out}")
    return rec


if __name__ == "__main__":
    import tyro

    main(tyro.cli(ProbeArgs))
