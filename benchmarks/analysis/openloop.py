"""Open loop on training frames: a policy's first action against the expert's, and which input moves it.

    python -m benchmarks.analysis.openloop [--run-dir benchmarks/assets/pi05_mini_base] [--step N] \
        [--task touch_top]

On `--frames` random frames of one task and config from the run's own training data: the Euclidean
distance (cm) from the predicted first action's left-arm xyz to the expert's, beside two references
(the current state, and another frame's expert action); then the same prediction with another frame's
state, with another frame's images, with both, and with another task's instruction, and how far each
moves it; and the left gripper command's error over the chunk, on every frame and on those whose expert
chunk opens or closes it. A policy that reads its images moves when they change; one that reads its
instruction moves when it names another task. JSON: benchmarks/results/openloop_<task>_<config>.json.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import sys

import jax
import numpy as np
import tyro

from benchmarks import policy
from benchmarks.data import loader as reader
from benchmarks.data.fileio import write_json
from benchmarks.sim.env import GRIP_CLOSE
from benchmarks.tasks import TASKS

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
LEFT_GRIPPER = 3  # action and state layout: left xyz, left gripper, right xyz, right gripper


@dataclasses.dataclass(frozen=True)
class OpenLoopArgs:
    run_dir: str = "benchmarks/assets/pi05_mini_base"
    step: int | None = None  # the run's checkpoint step (None: its latest)
    task: str = "touch_top"
    config: str = "clean"
    frames: int = 48
    num_steps: int = 10  # sampler steps
    seed: int = 0
    out: str | None = None


def run(a: OpenLoopArgs) -> dict:
    pol = policy.load_policy(a.run_dir, a.step)
    root = pol.meta["config"]["data"]["root"]
    fr = reader.load_frames(root, tasks=(a.task,), configs=(a.config,), horizon=pol.host_cfg.horizon)
    idx = np.random.default_rng(a.seed).choice(len(fr["state"]), a.frames, replace=False)
    other = np.roll(idx, 1)  # each frame paired with another one
    act = policy.make_actor(pol, "base" if not pol.grafted else "graft", a.num_steps)

    # The next of the run's own tasks (the registry's when it trained on one): its instruction names
    # another task the policy has learned, in this task's scene.
    names = list(pol.meta["config"]["data"].get("tasks") or ())
    names = names if a.task in names and len(names) > 1 else sorted(TASKS)
    other_task = names[(names.index(a.task) + 1) % len(names)]

    def chunk(state_idx, image_idx, instruction=None):
        raw = {k: fr[k][image_idx] for k in ("rgb", "depth_mm", "K", "T_cam_to_world")}
        raw["state"] = fr["state"][state_idx]
        raw["instruction"] = [instruction or fr["instruction"][j] for j in idx]
        return act(raw, jax.random.PRNGKey(a.seed))[0]

    def first_xyz(state_idx, image_idx, instruction=None):
        return chunk(state_idx, image_idx, instruction)[:, 0, :3]

    cm = lambda x, y: float(np.linalg.norm(x - y, axis=1).mean() * 100)  # noqa: E731
    expert = fr["actions"][idx][:, 0, :3]
    own_chunk = chunk(idx, idx)
    own = own_chunk[:, 0, :3]
    # The left gripper command over the chunk (action dim 3), on every frame and on the frames whose expert
    # chunk opens or closes it: a policy that never grasps is wrong exactly there.
    grip_expert = fr["actions"][idx][:, : own_chunk.shape[1], LEFT_GRIPPER]
    grip_state = np.broadcast_to(fr["state"][idx][:, LEFT_GRIPPER, None], grip_expert.shape)
    switches = np.ptp(grip_expert, axis=1) > GRIP_CLOSE  # the command crosses the close threshold
    mae = lambda x, keep: float(np.abs(x - grip_expert)[keep].mean()) if keep.any() else None  # noqa: E731
    every = np.ones(len(idx), bool)
    rec = {"command": "python -m benchmarks.analysis.openloop " + " ".join(sys.argv[1:]),
           "args": dataclasses.asdict(a),
           "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
           "device": str(jax.devices()[0]), "frames_available": int(len(fr["state"])),
           "cm_to_expert": {"prediction": cm(own, expert), "state": cm(fr["state"][idx][:, :3], expert),
                            "another_frames_expert": cm(fr["actions"][other][:, 0, :3], expert)},
           "left_gripper_abs_error": {
               "prediction": mae(own_chunk[:, :, LEFT_GRIPPER], every), "state": mae(grip_state, every),
               "switching_frames": int(switches.sum()),
               "prediction_switching": mae(own_chunk[:, :, LEFT_GRIPPER], switches),
               "state_switching": mae(grip_state, switches)},
           "other_task": other_task, "cm_moved": {}}
    swaps = {"other_state": (other, idx), "other_images": (idx, other), "both": (other, other)}
    for name, (s, i) in swaps.items():
        rec["cm_moved"][name] = cm(first_xyz(s, i), own)
    rec["cm_moved"]["other_instruction"] = cm(first_xyz(idx, idx, TASKS[other_task].instruction), own)
    path = a.out or os.path.join(ROOT, "benchmarks", "results", f"openloop_{a.task}_{a.config}.json")
    write_json(path, rec)
    print(json.dumps({k: rec[k] for k in ("cm_to_expert", "left_gripper_abs_error", "cm_moved")}, indent=1))
    print(f"wrote {path}")
    return rec


def main() -> None:
    run(tyro.cli(OpenLoopArgs))


if __name__ == "__main__":
    main()
