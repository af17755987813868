"""One grasp trial in MuJoCo: drive the gripper along a grasp's poses, close, lift, hold.

The sequence (simulated time): settle (the object comes to rest on the table, the hand waits
at the *approach* pose, ``approach_distance`` back along the first pose's approach axis) ->
travel through the grasp's ordered poses up to its ``grasp`` pose (the last pose named
``"grasp"``, else the last pose; poses after it are ignored). A pose's ``opening`` +
``clearance`` (at most, and by default, ``MAX_OPENING``) is the jaw's state *at* that pose:
the hand starts with the first pose's opening, keeps the opening of the pose it leaves while
it moves, and at the grasp pose opens/closes to the grasp's opening (``dwell_time``) -> close:
both finger targets move in at ``closing_speed`` past the closed position, so each finger
stops on the object with the force limit ``grip_force`` -> lift ``lift_height`` along +z ->
optional shake -> hold ``hold_time``. Hand motions are minimum-jerk in position and slerp in
orientation.

Outcome (:class:`TrialResult`):

* ``"collision"``: before the closing starts, the hand penetrates the object or the table
  deeper than ``collision_depth``, or pushes the object by more than ``push_distance`` (the
  trial stops there);
* ``"empty_closure"``: after closing, not both fingers touch the object;
* ``"slip"``: at the end the object has not risen ``success_height`` or does not touch both
  fingers; ``detail`` names the phase where it first slipped (> 1 cm against the hand or
  lost a finger);
* ``"success"`` otherwise.

Grasps are in the mesh's frame (metres), gravity along its -z, the table at its lowest point.
Deterministic: the same mesh, grasp and params give the same trajectory bit for bit (MuJoCo
runs single-threaded; the only randomness is the optional pose noise, drawn from ``seed``).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, fields

import numpy as np
import trimesh
from shapespace.core.data.grasps import Grasp
from shapespace.core.errors import InvalidInputError
from shapespace.core.grasping.physics.collision import (
    DecompositionParams,
    collision_hulls,
    prepare_mesh,
)
from shapespace.core.grasping.physics.gripper import MAX_OPENING
from shapespace.core.grasping.physics.scene import SceneIds, build_scene
from shapespace.core.transforms import (
    axis_angle_to_matrix,
    matrix_to_quaternion,
    quaternion_to_matrix,
)

CAUSES = ("success", "collision", "empty_closure", "slip")
CLOSED_TARGET = -0.02  # finger target past closed (m): a finger on the object saturates


@dataclass(frozen=True)
class TrialParams:
    """Physical and procedural settings of a trial (SI units)."""

    density: float = 1000.0  # kg/m³ of the object's solid
    friction: float = 1.0  # pad-object sliding friction (rubber pads)
    torsion: float = 0.005  # pad-object torsional friction (m)
    table_friction: float = 0.5
    grip_force: float = 40.0  # N per finger (actuator force limit)
    lift_height: float = 0.15
    lift_speed: float = 0.15  # m/s (average)
    success_height: float = 0.10  # the object must rise this much
    hold_time: float = 2.0
    shake: bool = False
    shake_amplitude: float = 0.02  # m, horizontal circle
    shake_frequency: float = 2.0  # Hz
    shake_time: float = 1.0
    approach_distance: float = 0.10  # start this far back along the first pose's approach
    clearance: float = 0.01  # jaw opening beyond each pose's `opening` while travelling
    speed: float = 0.25  # m/s hand travel (average)
    angular_speed: float = 2.0  # rad/s
    closing_speed: float = 0.1  # m/s per finger
    settle_time: float = 0.3
    dwell_time: float = 0.1  # at the grasp pose before closing
    collision_depth: float = 5e-4  # m of hand penetration that counts as a collision
    push_distance: float = 0.005  # m the hand may move the object before closing
    timestep: float = 0.002
    contact_timeconst: float = 0.01  # MuJoCo solref time constant of contacts (s)
    record_rate: float = 50.0  # Hz of the recorded trajectory
    position_noise: float = 0.0  # m, std of a random offset of the whole grasp
    rotation_noise: float = 0.0  # degrees, std of a random rotation about the grasp point
    seed: int = 0


@dataclass(frozen=True)
class TrialResult:
    """The outcome of a trial and its recorded trajectory (``T`` samples at ``times``).

    ``hand_pos`` ``(T, 3)`` / ``hand_quat`` ``(T, 4)`` wxyz: the hand frame (= grasp pose
    frame) in the mesh frame; ``fingers`` ``(T, 2)``: left/right pad offsets (m; jaw opening
    = their sum); ``object_pos`` / ``object_quat``: the object body's pose (the mesh frame's
    origin and rotation: a vertex ``v`` is at ``R(q) v + p``); ``phases``: ``(name, start s)``.
    """

    success: bool
    cause: str
    detail: str
    lifted: float  # m the object's centre of mass rose by the end
    contacts: tuple[bool, bool]  # left, right finger touch the object at the end
    grip_opening: float  # jaw opening after closing (m)
    times: np.ndarray
    hand_pos: np.ndarray
    hand_quat: np.ndarray
    fingers: np.ndarray
    object_pos: np.ndarray
    object_quat: np.ndarray
    phases: tuple[tuple[str, float], ...]
    sim_time: float  # simulated seconds
    seconds: float  # wall-clock seconds of the simulation (without the decomposition)
    hulls: int  # convex pieces of the object


def _check_params(p: TrialParams) -> None:
    if not isinstance(p, TrialParams):
        raise InvalidInputError("params must be a TrialParams")
    for f in fields(p):
        v = getattr(p, f.name)
        if f.name in ("shake", "seed"):
            continue
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise InvalidInputError(f"params.{f.name} must be a finite non-negative number")
    for name in ("density", "friction", "grip_force", "timestep", "speed", "angular_speed",
                 "closing_speed", "lift_speed", "record_rate"):
        if getattr(p, name) <= 0:
            raise InvalidInputError(f"params.{name} must be positive")
    if not 1e-4 <= p.timestep <= 0.01:
        raise InvalidInputError("params.timestep must lie in [1e-4, 0.01] s")
    if p.contact_timeconst < 2 * p.timestep:
        raise InvalidInputError("params.contact_timeconst must be at least 2 timesteps")
    total = p.settle_time + p.hold_time + p.shake_time + p.lift_height / p.lift_speed
    if total > 60.0:
        raise InvalidInputError("params: a trial is limited to 60 s of simulated time")


def _waypoints(grasp: Grasp, p: TrialParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions ``(K, 3)``, rotations ``(K, 3, 3)`` and jaw openings ``(K,)`` from the
    approach pose to the grasp pose."""
    if not isinstance(grasp, Grasp) or not grasp.poses:
        raise InvalidInputError("grasp: expected a Grasp with at least one pose")
    names = [q.name for q in grasp.poses]
    k = len(names) - 1 - names[::-1].index("grasp") if "grasp" in names else len(names) - 1
    poses = grasp.poses[: k + 1]
    P = np.stack([np.asarray(q.position, float).reshape(3) for q in poses])
    Q = np.stack([np.asarray(q.quaternion, float).reshape(4) for q in poses])
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(Q))) or np.any(
        np.linalg.norm(Q, axis=1) < 1e-9
    ):
        raise InvalidInputError("grasp: positions and quaternions must be finite")
    R = quaternion_to_matrix(Q / np.linalg.norm(Q, axis=1, keepdims=True))
    opening = []
    for q in poses:
        o = float(q.params.get("opening", MAX_OPENING)) if q.params else MAX_OPENING
        if not math.isfinite(o) or o < 0:
            raise InvalidInputError("grasp: 'opening' must be a non-negative number")
        opening.append(min(MAX_OPENING, o + p.clearance))
    if p.position_noise > 0 or p.rotation_noise > 0:  # one rigid error of the whole grasp
        rng = np.random.default_rng(p.seed)
        offset = rng.normal(0.0, p.position_noise, 3)
        axis = rng.normal(size=3)
        angle = math.radians(rng.normal(0.0, p.rotation_noise))
        Rn = axis_angle_to_matrix(axis / np.linalg.norm(axis), angle)
        P = (P - P[-1]) @ Rn.T + P[-1] + offset
        R = Rn[None] @ R
    start = P[0] - p.approach_distance * R[0][:, 2]
    return (np.concatenate([start[None], P]), np.concatenate([R[:1], R]),
            np.array([opening[0], *opening]))


def _min_jerk(u: np.ndarray) -> np.ndarray:
    return u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)


def _slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Quaternions ``(n, 4)`` from ``q0`` to ``q1`` (``(4,)`` wxyz) at fractions ``s``."""
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        out = q0[None] + s[:, None] * (q1 - q0)[None]
    else:
        th = math.acos(d)
        out = (np.sin((1 - s) * th)[:, None] * q0 + np.sin(s * th)[:, None] * q1) / math.sin(th)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


class _Sim:
    """Steps the model and records; one per trial (holds the MuJoCo data)."""

    def __init__(self, model, ids: SceneIds, p: TrialParams):
        import mujoco

        self.mj, self.model, self.ids, self.p = mujoco, model, ids, p
        self.data = mujoco.MjData(model)
        n = model.ngeom
        self.left = np.zeros(n, bool)
        self.left[list(ids.left_geoms)] = True
        self.right = np.zeros(n, bool)
        self.right[list(ids.right_geoms)] = True
        self.hand = np.zeros(n, bool)
        self.hand[list(ids.hand_geoms)] = True
        self.obj = np.zeros(n, bool)
        self.obj[list(ids.object_geoms)] = True
        self.every = max(1, round(1.0 / (p.record_rate * p.timestep)))
        self.steps = 0
        self.rec: list[tuple] = []
        self.phases: list[tuple[str, float]] = []

    def phase(self, name: str) -> None:
        self.phases.append((name, float(self.data.time)))

    def set_hand(self, pos: np.ndarray, quat: np.ndarray) -> None:
        self.data.mocap_pos[self.ids.target_mocap] = pos
        self.data.mocap_quat[self.ids.target_mocap] = quat

    def set_jaw(self, half_target: float) -> None:
        self.data.ctrl[list(self.ids.actuators)] = half_target

    def record(self) -> None:
        d, i = self.data, self.ids
        self.rec.append((float(d.time), d.xpos[i.hand_body].copy(), d.xquat[i.hand_body].copy(),
                         d.qpos[list(i.finger_qpos)].copy(), d.xpos[i.object_body].copy(),
                         d.xquat[i.object_body].copy()))

    def step(self) -> None:
        self.mj.mj_step(self.model, self.data)
        self.steps += 1
        if self.steps % self.every == 0:
            self.record()

    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Geom pairs ``(ncon,)`` x2 and penetration distances of the current contacts."""
        c = self.data.contact
        n = self.data.ncon
        return np.asarray(c.geom1[:n]), np.asarray(c.geom2[:n]), np.asarray(c.dist[:n])

    def hand_collision(self, depth: float) -> str | None:
        """``"object"``/``"table"`` when the hand penetrates it deeper than ``depth``."""
        g1, g2, dist = self.pairs()
        deep = dist < -depth
        h1, h2 = self.hand[g1], self.hand[g2]
        o1, o2 = self.obj[g1], self.obj[g2]
        if np.any(deep & ((h1 & o2) | (h2 & o1))):
            return "object"
        t = self.ids.table_geom
        if np.any(deep & ((h1 & (g2 == t)) | (h2 & (g1 == t)))):
            return "table"
        return None

    def touching(self) -> tuple[bool, bool]:
        """Whether the left / right finger touches the object now."""
        g1, g2, _ = self.pairs()
        o1, o2 = self.obj[g1], self.obj[g2]
        left = bool(np.any((self.left[g1] & o2) | (self.left[g2] & o1)))
        right = bool(np.any((self.right[g1] & o2) | (self.right[g2] & o1)))
        return left, right

    def fingers(self) -> np.ndarray:
        return self.data.qpos[list(self.ids.finger_qpos)].copy()


def _move(sim: _Sim, P0, q0, P1, q1, jaw: float, duration: float, check=None):
    """Drive the mocap target from ``(P0, q0)`` to ``(P1, q1)`` over ``duration`` s (min-jerk,
    slerp) with the jaw at the opening ``jaw`` (m). ``check()`` after each step may
    return a reason to stop; returns it (or ``None``)."""
    n = max(1, math.ceil(duration / sim.p.timestep))
    s = _min_jerk(np.arange(1, n + 1) / n)
    pos = P0[None] + s[:, None] * (P1 - P0)[None]
    quat = _slerp(q0, q1, s)
    sim.set_jaw(0.5 * jaw)
    for j in range(n):
        sim.set_hand(pos[j], quat[j])
        sim.step()
        if check is not None:
            reason = check()
            if reason:
                return reason
    return None


def run_trial(
    mesh: trimesh.Trimesh,
    grasp: Grasp,
    params: TrialParams = TrialParams(),
    cache_dir: str | os.PathLike | None = None,
    decomposition: DecompositionParams | None = None,
    hulls: list[trimesh.Trimesh] | None = None,
) -> TrialResult:
    """Simulate ``grasp`` (mesh frame, metres) on ``mesh`` (see the module docstring).

    ``hulls`` (the object's convex pieces) default to :func:`collision_hulls` of ``mesh``
    (cached in ``cache_dir``). Raises :class:`InvalidInputError` for unusable meshes, grasps
    or params.
    """
    p = params
    _check_params(p)
    solid = prepare_mesh(mesh)
    points, rots, openings = _waypoints(grasp, p)
    if hulls is None:
        hulls = collision_hulls(mesh, cache_dir, decomposition or DecompositionParams())
    model, ids = build_scene(hulls, solid, p.density, p.friction, p.torsion, p.table_friction,
                             p.timestep, p.contact_timeconst, p.grip_force)
    quats = matrix_to_quaternion(rots)
    t_wall = time.perf_counter()
    sim = _Sim(model, ids, p)
    d, mj = sim.data, sim.mj
    d.qpos[ids.hand_qpos: ids.hand_qpos + 3] = points[0]
    d.qpos[ids.hand_qpos + 3: ids.hand_qpos + 7] = quats[0]
    d.qpos[list(ids.finger_qpos)] = 0.5 * openings[0]
    sim.set_hand(points[0], quats[0])
    sim.set_jaw(0.5 * openings[0])
    mj.mj_forward(model, d)
    sim.record()
    cause, detail = None, ""

    rest = None  # the object's position after settling

    def collided() -> str | None:
        where = sim.hand_collision(p.collision_depth)
        if where is None and rest is not None:
            moved = np.linalg.norm(d.xipos[ids.object_body] - rest)
            where = "object (pushed it)" if moved > p.push_distance else None
        return where

    sim.phase("settle")
    where = collided()
    for _ in range(math.ceil(p.settle_time / p.timestep)):
        if where:
            break
        sim.step()
        where = collided()
    if where:
        cause, detail = "collision", f"the hand starts inside the {where}"
    com0 = d.xipos[ids.object_body].copy()
    rest = com0
    names = ["approach", *[q.name for q in grasp.poses[: len(points) - 1]]]
    for k in range(1, len(points)):
        if cause:
            break
        sim.phase(f"to {names[k]}")
        dist = float(np.linalg.norm(points[k] - points[k - 1]))
        ang = float(np.arccos(np.clip(abs(np.dot(quats[k], quats[k - 1])), 0, 1)) * 2)
        duration = max(0.2, dist / p.speed, ang / p.angular_speed)
        where = _move(sim, points[k - 1], quats[k - 1], points[k], quats[k], openings[k - 1],
                      duration, collided)
        if where:
            cause, detail = "collision", f"the hand hits the {where} on the way to {names[k]}"
    if not cause:
        sim.phase("close")
        sim.set_jaw(0.5 * openings[-1])  # opened to the grasp's opening
        for _ in range(math.ceil(p.dwell_time / p.timestep)):
            sim.step()
        cause, detail = _close(sim, float(openings[-1]))
    grip = float(sim.fingers().sum())
    slipped = _lift_and_hold(sim, points[-1], quats[-1]) if not cause else None
    if sim.rec[-1][0] != float(d.time):
        sim.record()
    lifted = float(d.xipos[ids.object_body][2] - com0[2])
    contacts = sim.touching()
    if not cause:
        if lifted >= p.success_height and all(contacts):
            cause = "success"
            detail = f"(slipped a little during {slipped})" if slipped else ""
        else:
            cause = "slip"
            detail = (f"slipped during {slipped or 'hold'}; at the end risen "
                      f"{lifted * 100:.1f} cm, fingers touching {contacts}")
    seconds = time.perf_counter() - t_wall
    t, hp, hq, fg, op, oq = (np.array(a) for a in zip(*sim.rec, strict=True))
    return TrialResult(
        success=cause == "success", cause=cause, detail=detail, lifted=lifted,
        contacts=contacts, grip_opening=grip, times=t, hand_pos=hp, hand_quat=hq, fingers=fg,
        object_pos=op, object_quat=oq, phases=tuple(sim.phases), sim_time=float(d.time),
        seconds=seconds, hulls=len(hulls),
    )


def _close(sim: _Sim, opening: float) -> tuple[str | None, str]:
    """Close both fingers until they stall at the force limit (or close on nothing)."""
    p, d, ids = sim.p, sim.data, sim.ids
    half = 0.5 * opening
    n_ramp = math.ceil((half - CLOSED_TARGET) / p.closing_speed / p.timestep)
    stalled = 0
    for j in range(n_ramp + math.ceil(0.5 / p.timestep)):
        sim.set_jaw(2 * max(CLOSED_TARGET, half - (j + 1) * p.timestep * p.closing_speed))
        sim.step()
        force = np.abs(d.actuator_force[list(ids.actuators)])
        speed = np.abs(d.qvel[list(ids.finger_dof)])
        if np.all(force >= 0.95 * p.grip_force) and np.all(speed < 0.005):
            stalled += 1
            if stalled * p.timestep >= 0.05:
                break
        else:
            stalled = 0
        if np.all(sim.fingers() < 5e-4):
            break  # fully closed
    left, right = sim.touching()
    if left and right:
        return None, ""
    if not (left or right):
        return "empty_closure", "the fingers closed on nothing"
    side = "left" if left else "right"
    return "empty_closure", f"only the {side} finger touches the object"


def _lift_and_hold(sim: _Sim, P: np.ndarray, q: np.ndarray) -> str | None:
    """Lift, shake, hold; the phase where the object first slipped (> 1 cm against the hand,
    or a finger lost), if it did."""
    p, d, ids = sim.p, sim.data, sim.ids
    offset0 = d.xpos[ids.hand_body][2] - d.xipos[ids.object_body][2]
    first: list[str] = []

    def watch(name: str):
        def check():
            if not first:
                slipped = d.xpos[ids.hand_body][2] - d.xipos[ids.object_body][2] - offset0
                if slipped > 0.01 or not all(sim.touching()):
                    first.append(name)
            return None

        return check

    top = P + np.array([0.0, 0.0, p.lift_height])
    sim.phase("lift")
    _move(sim, P, q, top, q, 2 * CLOSED_TARGET, max(0.2, p.lift_height / p.lift_speed),
          watch("lift"))
    if p.shake and p.shake_time > 0:
        sim.phase("shake")
        check = watch("shake")
        n = math.ceil(p.shake_time / p.timestep)
        for j in range(1, n + 1):
            t = j * p.timestep
            env = math.sin(math.pi * t / p.shake_time) ** 2  # starts and ends at rest
            w = 2 * math.pi * p.shake_frequency * t
            a = p.shake_amplitude * env
            sim.set_hand(top + np.array([a * math.sin(w), a * (1 - math.cos(w)), 0.0]), q)
            sim.step()
            check()
    sim.phase("hold")
    check = watch("hold")
    sim.set_hand(top, q)
    for _ in range(math.ceil(p.hold_time / p.timestep)):
        sim.step()
        check()
    return first[0] if first else None


def result_to_json(result: TrialResult) -> dict:
    """``result`` as JSON-ready values (arrays as nested lists), e.g. for a REST reply."""
    out = {}
    for f in fields(result):
        v = getattr(result, f.name)
        if isinstance(v, np.ndarray):
            v = v.tolist()
        elif f.name == "phases":
            v = [{"name": n, "time": t} for n, t in v]
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out
