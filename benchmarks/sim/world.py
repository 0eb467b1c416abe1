"""The dual-arm tabletop world of the benchmark, built with mujoco.MjSpec from parameterised pieces.

Pieces: a table, task objects (box / sphere / capsule, free bodies), flat target markers, inactive-able
distractors, two mocap-driven top-down end effectors with two visible box fingers each, one overhead camera
and one wrist camera per end effector. Imports mujoco, jax and graft_jax.contract only (never hosts, rerun,
graft_jax models).

Frames and units (world frame, metres, z up): the robot sits at -x looking towards +x; the left arm works at
+y, the right arm at -y. The nominal table top is z = 0 (randomised +-5 cm). The end-effector point (TCP) is
the point between the fingertips; its body is the palm mocap body `left_palm` / `right_palm`, whose origin is
the TCP and whose orientation is always identity (top-down gripper, fingers split along world y).

What the renderer reads (contract with benchmarks/sim/render.py):
- Geometry lives in mjx.Data. The table, the overhead camera, the markers and the fingers sit on mocap
  bodies, so table-height and camera-pose randomisation move d.mocap_pos / d.mocap_quat; after
  env.reset / env.step (which end with env.poses), d.geom_xpos / geom_xmat / cam_xpos / cam_xmat are the
  truth for the current qpos.
- Per-world *model* fields live in WorldParams (env State.params): geom_size (random object sizes),
  geom_rgba (colours), light_dir / light_diffuse (lighting), eq_data (weld relposes). `model_for(m, params)`
  returns the mjx.Model of one world; call the renderer under vmap on (model_for(m, p), d) pairs
  (benchmarks.sim.observe.make_observe does this). One material for all geoms (mjx.ray needs one);
  colour is per-geom rgba.
- Cameras (MuJoCo convention: looks along -z of its frame, y up): `overhead` (primary view, id 0),
  `left_wrist` (1), `right_wrist` (2); fovy in m.cam_fovy. The wrist camera's optical centre is the
  end-effector anchor of the paper.

Grasp: one weld per (arm, graspable object), off at start; the env switches d.eq_active on when a gripper
closes with the object centre in its capture region (with relpose = the pose at that instant, written into
eq_data) and off when it opens. Inactive distractors are welded to a parking pose below the table.
Distractors collide with the table only (contype 2); task objects with the table and each other (contype 1).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from graft_jax.contract import VIEW_NAMES

Shape = Literal["box", "sphere", "capsule"]
ARMS = ("left", "right")

TABLE_HALF = (0.6, 0.75, 0.02)  # half extents (x, y, thickness): fills every jittered overhead view
OVERHEAD_POS = (0.0, 0.0, 0.95)  # above the nominal table top; looks straight down
OVERHEAD_FOVY = 45.0  # 0.95 m away: ~0.39 x 0.53 m half-extents at 72x96 (4:3)
WRIST_FOVY = 75.0
WRIST_CAM_POS = (-0.045, 0.0, 0.085)  # behind and above the TCP, pitched forward so the fingers are in view
WRIST_PITCH_DEG = 25.0
FINGER_HALF = (0.008, 0.005, 0.03)  # box half extents of one finger
FINGER_OPEN, FINGER_CLOSED = 0.045, 0.012  # half separation of the fingers (y), open / closed
PALM_HALF = (0.012, 0.055, 0.008)
PALM_Z = 0.063  # palm centre above the TCP
PARK = (0.0, 0.0, -2.0)  # where inactive distractors wait (below the table, out of every view)
DISTRACTOR_SHAPES = ("box", "sphere", "capsule")  # slot i has shape i % 3 (geom types are per model)
TOP_DOWN_QUAT = (np.sqrt(0.5), 0.0, 0.0, -np.sqrt(0.5))  # camera x = -y world (image right = right arm)
# Arm workspace (the env clips TCP targets to it): left arm, relative to the table top (z); the right arm
# mirrors y. Left y >= -0.05, right y <= 0.05, so a handover needs both arms.
WORKSPACE_LO = (-0.3, -0.05, 0.005)
WORKSPACE_HI = (0.3, 0.4, 0.4)
HOME = ((-0.15, 0.2, 0.25), (-0.15, -0.2, 0.25))  # TCP start per arm, relative to the table top (z)


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """A free rigid object. size is the MuJoCo geom size used at build time (reset may override it)."""

    name: str
    shape: Shape
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    graspable: bool = True


@dataclasses.dataclass(frozen=True)
class MarkerSpec:
    """A flat, non-colliding square drawn on the table (a target region); half is its half side."""

    name: str
    half: float
    rgba: tuple[float, float, float, float]


@dataclasses.dataclass(frozen=True)
class WorldSpec:
    objects: tuple[ObjectSpec, ...]
    markers: tuple[MarkerSpec, ...] = ()
    num_distractors: int = 0  # slots; reset activates 1-3 of them in the randomized config
    timestep: float = 0.01
    substeps: int = 5  # physics steps per control step: 20 Hz control at timestep 0.01
    table_rgba: tuple[float, float, float, float] = (0.55, 0.45, 0.35, 1.0)


@struct.dataclass
class WorldParams:
    """Per-world model fields (batched by vmap with the State)."""

    geom_size: jnp.ndarray  # [ngeom, 3]
    geom_rgba: jnp.ndarray  # [ngeom, 4]
    light_dir: jnp.ndarray  # [nlight, 3]
    light_diffuse: jnp.ndarray  # [nlight, 3]
    eq_data: jnp.ndarray  # [neq, 12]: anchor(3), relpos(3), relquat(4), torquescale, 0
    cam_fovy: jnp.ndarray  # [ncam] degrees: what the renderer and camera_calibration read as K


@dataclasses.dataclass(frozen=True, eq=False)  # identity hash: holds arrays
class World:
    """A compiled world: MuJoCo and MJX models and the index maps the env and tasks use."""

    spec: WorldSpec
    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    obj_body: np.ndarray  # [n_obj] body ids of task objects
    obj_geom: np.ndarray  # [n_obj]
    obj_qadr: np.ndarray  # [n_obj] qpos address of each free joint (pos 3, quat 4)
    obj_vadr: np.ndarray  # [n_obj] qvel address
    graspable: np.ndarray  # [n_grasp] indices into objects
    weld: np.ndarray  # [2, n_grasp] eq ids: arm x graspable object
    dis_body: np.ndarray  # [n_dis] distractor body ids
    dis_geom: np.ndarray
    dis_qadr: np.ndarray
    dis_eq: np.ndarray  # [n_dis] parking welds
    table_mocap: int
    table_geom: int
    camera_mocap: int
    palm_mocap: np.ndarray  # [2]
    finger_mocap: np.ndarray  # [2, 2] (arm, finger: +y then -y)
    marker_mocap: np.ndarray  # [n_markers]
    marker_geom: np.ndarray
    robot_geom: np.ndarray  # palm and finger geoms
    camera_ids: np.ndarray  # [3] in VIEW_NAMES order
    data0: mjx.Data  # mjx.make_data of the model, made once (cheaper than inside every traced reset)

    @property
    def control_dt(self) -> float:
        return self.spec.timestep * self.spec.substeps


def build(spec: WorldSpec) -> World:
    """Compile spec into a World (MuJoCo model, MJX model, index maps)."""
    mj_model = build_spec(spec).compile()
    m = mj_model

    def bid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)

    def gid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)

    def eid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, n)

    def mocap(n):
        return int(m.body_mocapid[bid(n)])

    objs = spec.objects
    dis = [f"distractor{i}" for i in range(spec.num_distractors)]
    grasp = [i for i, o in enumerate(objs) if o.graspable]
    obj_body = np.array([bid(o.name) for o in objs], np.int32)
    dis_body = np.array([bid(n) for n in dis], np.int32)
    robot = [gid(f"{a}_palm") for a in ARMS] + [gid(f"{a}_finger{k}") for a in ARMS for k in (0, 1)]
    return World(
        spec=spec,
        mj_model=mj_model,
        mjx_model=mjx.put_model(mj_model),  # JAX impl (the MJX default on CPU)
        obj_body=obj_body,
        obj_geom=np.array([gid(o.name) for o in objs], np.int32),
        obj_qadr=np.array([m.jnt_qposadr[m.body_jntadr[b]] for b in obj_body], np.int32),
        obj_vadr=np.array([m.jnt_dofadr[m.body_jntadr[b]] for b in obj_body], np.int32),
        graspable=np.array(grasp, np.int32),
        weld=np.array([[eid(f"grasp_{a}_{objs[i].name}") for i in grasp] for a in ARMS], np.int32).reshape(
            2, len(grasp)
        ),
        dis_body=dis_body,
        dis_geom=np.array([gid(n) for n in dis], np.int32),
        dis_qadr=np.array([m.jnt_qposadr[m.body_jntadr[b]] for b in dis_body], np.int32),
        dis_eq=np.array([eid(f"park_{n}") for n in dis], np.int32),
        table_mocap=mocap("table"),
        table_geom=gid("table"),
        camera_mocap=mocap("overhead_mount"),
        palm_mocap=np.array([mocap(f"{a}_palm") for a in ARMS], np.int32),
        finger_mocap=np.array([[mocap(f"{a}_finger{k}") for k in (0, 1)] for a in ARMS], np.int32),
        marker_mocap=np.array([mocap(mk.name) for mk in spec.markers], np.int32),
        marker_geom=np.array([gid(mk.name) for mk in spec.markers], np.int32),
        robot_geom=np.array(robot, np.int32),
        camera_ids=np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in VIEW_NAMES], np.int32
        ),
        data0=mjx.make_data(mj_model),
    )


def workspace_bounds() -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each [2, 3] (left, right arm): TCP bounds relative to the table top (add table_z to z)."""
    lo = np.array([WORKSPACE_LO, (WORKSPACE_LO[0], -WORKSPACE_HI[1], WORKSPACE_LO[2])])
    hi = np.array([WORKSPACE_HI, (WORKSPACE_HI[0], -WORKSPACE_LO[1], WORKSPACE_HI[2])])
    return lo, hi


def default_params(world: World) -> WorldParams:
    """The model's own per-world fields (the clean config before any task-specific sizes)."""
    m = world.mjx_model
    return WorldParams(
        geom_size=jnp.asarray(m.geom_size),
        geom_rgba=jnp.asarray(m.geom_rgba),
        light_dir=jnp.asarray(m.light_dir),
        light_diffuse=jnp.asarray(m.light_diffuse),
        eq_data=jnp.asarray(m.eq_data),
        cam_fovy=jnp.asarray(m.cam_fovy),
    )


def model_for(m: mjx.Model, params: WorldParams) -> mjx.Model:
    """The mjx.Model of one world: m with the per-world fields of params (call under vmap for a batch)."""
    return m.replace(
        geom_size=params.geom_size,
        geom_rgba=params.geom_rgba,
        light_dir=params.light_dir,
        light_diffuse=params.light_diffuse,
        eq_data=params.eq_data,
        cam_fovy=params.cam_fovy,
    )


def camera_quat(forward, up_hint=(1.0, 0.0, 0.0)) -> np.ndarray:
    """Quaternion of a MuJoCo camera looking along `forward` with image-up closest to up_hint."""
    f = np.asarray(forward, np.float64)
    z = -f / np.linalg.norm(f)  # MuJoCo cameras look along -z
    u = np.asarray(up_hint, np.float64)
    y = u - (u @ z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.stack([x, y, z], axis=1).reshape(-1))
    return q


def build_spec(spec: WorldSpec) -> mujoco.MjSpec:
    """The MjSpec of the world (exposed so tests and tools can inspect or extend it)."""
    s = mujoco.MjSpec()
    s.modelname = "spatial_graft_table"
    s.option.timestep = spec.timestep
    s.option.iterations = 8
    s.option.ls_iterations = 8
    s.add_material(name="matte", rgba=[1, 1, 1, 1])  # mjx.ray crashes on a model with no material
    wb = s.worldbody
    wb.add_light(
        name="key",
        pos=[0.3, 0.2, 2.0],
        dir=[-0.2, -0.1, -1.0],
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        diffuse=[0.7, 0.7, 0.7],
        castshadow=False,
    )

    def geom(body, name, gtype, size, rgba, pos=(0, 0, 0), collide=True):
        g = body.add_geom(
            name=name, type=gtype, size=list(size), rgba=list(rgba), pos=list(pos), material="matte"
        )
        if not collide:
            g.contype, g.conaffinity = 0, 0
        return g

    box, sphere, capsule = (
        mujoco.mjtGeom.mjGEOM_BOX,
        mujoco.mjtGeom.mjGEOM_SPHERE,
        mujoco.mjtGeom.mjGEOM_CAPSULE,
    )
    shapes = {"box": box, "sphere": sphere, "capsule": capsule}

    table = wb.add_body(name="table", mocap=True, pos=[0, 0, -TABLE_HALF[2]])
    geom(table, "table", box, TABLE_HALF, spec.table_rgba).conaffinity = 3  # objects (1) and distractors (2)

    cam_mount = wb.add_body(name="overhead_mount", mocap=True, pos=list(OVERHEAD_POS))
    cam_mount.add_camera(name="overhead", fovy=OVERHEAD_FOVY, quat=list(TOP_DOWN_QUAT))

    wrist_forward = (np.sin(np.deg2rad(WRIST_PITCH_DEG)), 0.0, -np.cos(np.deg2rad(WRIST_PITCH_DEG)))
    for a, y0 in zip(ARMS, (0.2, -0.2), strict=True):
        home = [-0.15, y0, 0.25]
        palm = wb.add_body(name=f"{a}_palm", mocap=True, pos=home)
        geom(palm, f"{a}_palm", box, PALM_HALF, (0.2, 0.2, 0.22, 1), pos=(0, 0, PALM_Z), collide=False)
        palm.add_camera(
            name=f"{a}_wrist", fovy=WRIST_FOVY, pos=list(WRIST_CAM_POS), quat=list(camera_quat(wrist_forward))
        )
        for k, sgn in enumerate((1.0, -1.0)):
            f = wb.add_body(
                name=f"{a}_finger{k}", mocap=True, pos=[home[0], home[1] + sgn * FINGER_OPEN, home[2]]
            )
            geom(
                f,
                f"{a}_finger{k}",
                box,
                FINGER_HALF,
                (0.3, 0.3, 0.32, 1),
                pos=(0, 0, FINGER_HALF[2] - 0.005),
                collide=False,
            )

    for mk in spec.markers:
        b = wb.add_body(name=mk.name, mocap=True, pos=[0, 0, 0.0005])
        geom(b, mk.name, box, (mk.half, mk.half, 0.0005), mk.rgba, collide=False)

    for i, o in enumerate(spec.objects):
        b = wb.add_body(name=o.name, pos=[0.0, 0.1 * i, 0.05])
        b.add_freejoint(name=o.name)
        geom(b, o.name, shapes[o.shape], o.size, o.rgba)
    for i in range(spec.num_distractors):
        n = f"distractor{i}"
        b = wb.add_body(name=n, pos=[PARK[0] + 0.2 * i, PARK[1], PARK[2]])
        b.add_freejoint(name=n)
        g = geom(b, n, shapes[DISTRACTOR_SHAPES[i % 3]], (0.02, 0.02, 0.02), (0.5, 0.5, 0.5, 1))
        # distractors collide with the table only: fewer MJX collision pairs (compile and step time);
        # reset keeps them clear of every object and target, and objects are carried above them
        g.contype, g.conaffinity = 2, 0

    weld = mujoco.mjtEq.mjEQ_WELD
    for a in ARMS:
        for o in spec.objects:
            if o.graspable:
                s.add_equality(
                    name=f"grasp_{a}_{o.name}",
                    type=weld,
                    objtype=mujoco.mjtObj.mjOBJ_BODY,
                    name1=f"{a}_palm",
                    name2=o.name,
                    active=False,
                    data=[0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0],
                    solref=[0.02, 1.0],
                )
    for i in range(spec.num_distractors):
        n = f"distractor{i}"
        s.add_equality(
            name=f"park_{n}",
            type=weld,
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            name1="world",
            name2=n,
            active=True,
            data=[0, 0, 0, PARK[0] + 0.2 * i, PARK[1], PARK[2], 1, 0, 0, 0, 1, 0],
        )
    return s
