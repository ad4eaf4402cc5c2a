"""Physics-grounded affordance labels: one experiment per affordance, robot limits as thresholds.

Why: no affordance dataset can be downloaded here, so the ground truth is what a robot
with known limits can physically do to the object (docs/design.md §7). Every test builds the
object in a *fresh* pybullet DIRECT client (no state leaks between tests, so results
are reproducible and order-independent), places it at rest with yaw 0, runs a bounded
experiment and returns a :class:`LabelResult` ``(label, margin)``. The margin is
continuous and dimensionless (mostly "fraction of the threshold"); its sign always
agrees with the label (margin > 0 ⇔ label 1).

New affordances join by adding a function to :data:`LABEL_TESTS` (see :func:`register_label_test`).
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .catalogue import BuiltBody, ObjectSpec, create_body, place_on_ground


@dataclass(frozen=True)
class RobotLimits:
    """The robot's physical limits; every label threshold is one of these, named and documented."""

    # movable: push at the COM
    push_force_n: float = 20.0  # horizontal push the arm can apply
    push_duration_s: float = 1.0
    push_min_travel_m: float = 0.03  # moved more than this ⇒ movable
    # graspable: a two-finger jaw
    jaw_max_width_m: float = 0.085  # widest opening of the gripper
    jaw_force_n: float = 40.0  # squeeze force of the jaw
    finger_friction: float = 1.0  # rubber finger pads
    lift_height_m: float = 0.10  # lift it this high ...
    lift_hold_fraction: float = 0.8  # ... and the object must follow at least this fraction
    # liftable: payload + a two-plate (bimanual) squeeze
    max_payload_kg: float = 3.0
    plate_max_width_m: float = 0.50
    plate_force_n: float = 60.0
    # rollable
    roll_speed_mps: float = 0.6  # initial push speed
    roll_time_s: float = 2.0
    roll_min_travel_m: float = 0.25
    roll_min_rotation_rad: float = 2.0
    # stackable / supportable: what stays on top
    stack_offset_fraction: float = 0.10  # a copy dropped this far off-centre (fraction of its length)
    support_box_half_extents_m: tuple[float, float, float] = (0.05, 0.05, 0.015)  # 10 × 10 × 3 cm
    support_box_mass_kg: float = 0.5
    support_offset_m: float = 0.01  # placed this far off the COM: a perfectly centred box balances on a ball
    stay_max_tilt_rad: float = math.radians(25.0)
    stay_time_s: float = 1.5
    # containable: marbles on a grid
    contain_ball_diameter_m: float = 0.015
    contain_grid: int = 3  # grid × grid marbles
    contain_grid_fraction: float = 0.5  # the grid spans this fraction of the footprint
    contain_min_balls: int = 2
    contain_settle_s: float = 0.8  # drop and settle time
    # a marble counts only if horizontal rays from it hit the object all round (a dip in a duck's back is no cup)
    # openable
    open_force_n: float = 10.0  # pull at the handle
    open_time_s: float = 1.0
    open_min_fraction: float = 0.30  # of the joint's range
    # traversable: a small four-wheel-drive rover drives onto and over it (straight along +x)
    rover_wheel_radius_m: float = 0.04
    rover_half_extents_m: tuple[float, float, float] = (0.12, 0.08, 0.025)  # chassis box
    rover_ground_clearance_m: float = 0.03  # chassis floor 1 cm below the axles (0.75 × wheel radius)
    rover_mass_kg: float = 2.0  # chassis; plus 4 × 0.1 kg wheels
    rover_wheel_friction: float = 1.2  # rubber tyres; bullet multiplies: μ on a surface = 1.2 × its material's
    rover_speed_mps: float = 0.3
    rover_wheel_torque_nm: float = 1.5  # per wheel (stall torque of a small gear motor)
    rover_max_tilt_rad: float = math.radians(45.0)
    traverse_max_object_motion_m: float = 0.05
    traverse_max_time_s: float = 8.0
    traverse_stall_time_s: float = 1.5  # no forward progress (< 1 cm) for this long ⇒ stuck, stop early
    # simulation
    time_step_s: float = 1.0 / 240.0
    settle_time_s: float = 0.25
    ground_friction: float = 1.0  # bullet multiplies frictions: the material's value is the effective one


class LabelResult(NamedTuple):
    label: int
    margin: float


def _result(ok: bool, margin: float) -> LabelResult:
    """Force the margin's sign to agree with the label (and keep it finite and rounded)."""
    m = float(np.clip(margin, -10.0, 10.0))
    m = max(m, 1e-4) if ok else min(m, -1e-4)
    return LabelResult(int(ok), round(m, 5))


# ----------------------------------------------------------------------------- client plumbing


class PhysicsClient:
    """A pybullet DIRECT client exposing the module API bound to its id (quiet, unlike BulletClient)."""

    def __init__(self) -> None:
        import pybullet

        self._pb = pybullet
        self.id = pybullet.connect(pybullet.DIRECT)
        if self.id < 0:
            raise RuntimeError("pybullet could not open a DIRECT client")

    def __getattr__(self, name: str):
        attr = getattr(self._pb, name)
        if callable(attr):
            return functools.partial(attr, physicsClientId=self.id)
        return attr

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._pb.disconnect(physicsClientId=self.id)


@contextlib.contextmanager
def physics_world(limits: RobotLimits) -> Iterator[tuple[PhysicsClient, int]]:
    """A fresh world: gravity, fixed time step, a ground plane. Always disconnected afterwards."""
    pb = PhysicsClient()
    try:
        pb.setGravity(0, 0, -9.81)
        pb.setPhysicsEngineParameter(fixedTimeStep=limits.time_step_s, numSolverIterations=50,
                                     deterministicOverlappingPairs=1)
        plane = pb.createMultiBody(0, pb.createCollisionShape(pb.GEOM_PLANE))
        pb.changeDynamics(plane, -1, lateralFriction=limits.ground_friction, restitution=0.0)
        yield pb, plane
    finally:
        pb.close()


def _steps(limits: RobotLimits, seconds: float) -> int:
    return max(1, int(round(seconds / limits.time_step_s)))


def _step(pb, n: int) -> None:
    for _ in range(n):
        pb.stepSimulation()


def _aabb(pb, body: int) -> tuple[np.ndarray, np.ndarray]:
    boxes = [pb.getAABB(body, link) for link in range(-1, pb.getNumJoints(body))]
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    return lo, hi


def _com(pb, body: int) -> np.ndarray:
    return np.asarray(pb.getBasePositionAndOrientation(body)[0])


def _tilt(pb, body: int) -> float:
    """Angle between the body's z axis and world up."""
    q = pb.getBasePositionAndOrientation(body)[1]
    m = np.asarray(pb.getMatrixFromQuaternion(q)).reshape(3, 3)
    return float(math.acos(np.clip(m[2, 2], -1.0, 1.0)))


def _settled_object(pb, spec: ObjectSpec, limits: RobotLimits, x: float = 0.0) -> BuiltBody:
    built = create_body(pb, spec)
    place_on_ground(pb, built.body, x=x)
    _step(pb, _steps(limits, limits.settle_time_s))
    return built


def _touching(pb, a: int, b: int) -> bool:
    return len(pb.getContactPoints(bodyA=a, bodyB=b)) > 0


def _box_body(pb, half_extents, mass: float, pos, friction: float, rgba=(0.3, 0.3, 0.3, 1)) -> int:
    col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=list(half_extents))
    body = pb.createMultiBody(mass, col, -1, list(pos))
    pb.changeDynamics(body, -1, lateralFriction=friction, restitution=0.0)
    return body


# ----------------------------------------------------------------------------- the tests


def experiment_movable(spec: ObjectSpec, limits: RobotLimits) -> LabelResult:
    """Push with ``push_force_n`` at the COM for ``push_duration_s``: moves > ``push_min_travel_m``."""
    with physics_world(limits) as (pb, _plane):
        obj = _settled_object(pb, spec, limits)
        start = _com(pb, obj.body)
        for _ in range(_steps(limits, limits.push_duration_s)):
            pb.applyExternalForce(obj.body, -1, [limits.push_force_n, 0, 0], _com(pb, obj.body).tolist(),
                                  pb.WORLD_FRAME)
            pb.stepSimulation()
        travel = float(np.linalg.norm((_com(pb, obj.body) - start)[:2]))
    return _result(travel > limits.push_min_travel_m, travel / limits.push_min_travel_m - 1.0)


def _squeeze_lift(pb, plane: int, body: int, limits: RobotLimits, pad_half: tuple[float, float, float],
                  force: float) -> float:
    """Close two pads on the object's narrow horizontal axis, lift; return the fraction it followed."""
    lo, hi = _aabb(pb, body)
    ext = hi - lo
    axis = int(np.argmin(ext[:2]))
    other = 1 - axis
    com = _com(pb, body)
    centre = np.array([com[0], com[1], (lo[2] + hi[2]) / 2])
    pads, cids, targets = [], [], []
    for side in (-1, 1):
        half = [0.0, 0.0, pad_half[2]]
        half[axis], half[other] = pad_half[0], pad_half[1]
        pos = centre.copy()
        pos[axis] += side * (ext[axis] / 2 + pad_half[0] + 0.01)
        pad = _box_body(pb, half, 0.2, pos, limits.finger_friction)
        pb.setCollisionFilterPair(pad, plane, -1, -1, 0)
        cid = pb.createConstraint(pad, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos.tolist())
        pads.append(pad)
        cids.append(cid)
        closed = centre.copy()
        closed[axis] += side * pad_half[0] * 0.5  # aim past the surface: the constraint saturates at `force`
        targets.append((pos, closed))
    close_n = _steps(limits, 0.3)
    for k in range(close_n):
        a = (k + 1) / close_n
        for cid, (open_pos, closed) in zip(cids, targets, strict=True):
            pb.changeConstraint(cid, (open_pos + a * (closed - open_pos)).tolist(), maxForce=force)
        pb.stepSimulation()
    start_z = _com(pb, body)[2]
    lift_n = _steps(limits, 0.5)
    for k in range(lift_n):
        dz = limits.lift_height_m * (k + 1) / lift_n
        for cid, (_open, closed) in zip(cids, targets, strict=True):
            pb.changeConstraint(cid, (closed + [0, 0, dz]).tolist(), maxForce=force)
        pb.stepSimulation()
    _step(pb, _steps(limits, 0.3))
    return float((_com(pb, body)[2] - start_z) / limits.lift_height_m)


def _narrow_width(pb, body: int) -> float:
    lo, hi = _aabb(pb, body)
    return float(min(hi[0] - lo[0], hi[1] - lo[1]))


def experiment_graspable(spec: ObjectSpec, limits: RobotLimits) -> LabelResult:
    """Narrow width ≤ ``jaw_max_width_m`` and a ``jaw_force_n`` jaw holds it through a ``lift_height_m`` lift."""
    with physics_world(limits) as (pb, plane):
        obj = _settled_object(pb, spec, limits)
        width = _narrow_width(pb, obj.body)
        width_margin = 1.0 - width / limits.jaw_max_width_m
        if width_margin <= 0:
            return _result(False, width_margin)
        followed = _squeeze_lift(pb, plane, obj.body, limits, (0.005, 0.01, 0.02), limits.jaw_force_n)
    hold_margin = followed - limits.lift_hold_fraction
    return _result(hold_margin > 0, min(hold_margin, width_margin))


def experiment_liftable(spec: ObjectSpec, limits: RobotLimits) -> LabelResult:
    """Mass ≤ ``max_payload_kg`` and a two-plate squeeze (``plate_force_n``, ≥ the jaw) lifts it."""
    with physics_world(limits) as (pb, plane):
        obj = _settled_object(pb, spec, limits)
        mass_margin = 1.0 - obj.mass / limits.max_payload_kg
        if mass_margin <= 0:
            return _result(False, mass_margin)
        width = _narrow_width(pb, obj.body)
        if width > limits.plate_max_width_m:
            return _result(False, min(mass_margin, 1.0 - width / limits.plate_max_width_m))
        followed = _squeeze_lift(pb, plane, obj.body, limits, (0.01, 0.08, 0.08), limits.plate_force_n)
    hold_margin = followed - limits.lift_hold_fraction
    return _result(hold_margin > 0, min(hold_margin, mass_margin))


def experiment_rollable(spec: ObjectSpec, limits: RobotLimits) -> LabelResult:
    """Launched at ``roll_speed_mps`` along its narrow axis, it travels and turns enough in ``roll_time_s``."""
    with physics_world(limits) as (pb, _plane):
        obj = _settled_object(pb, spec, limits)
        lo, hi = _aabb(pb, obj.body)
        direction = [0.0, 0.0, 0.0]
        direction[int(np.argmin((hi - lo)[:2]))] = limits.roll_speed_mps
        pb.resetBaseVelocity(obj.body, direction, [0, 0, 0])
        start = _com(pb, obj.body)
        turned = 0.0
        for _ in range(_steps(limits, limits.roll_time_s)):
            pb.stepSimulation()
            turned += float(np.linalg.norm(pb.getBaseVelocity(obj.body)[1])) * limits.time_step_s
        travel = float(np.linalg.norm((_com(pb, obj.body) - start)[:2]))
    margin = min(travel / limits.roll_min_travel_m - 1.0, turned / limits.roll_min_rotation_rad - 1.0)
    return _result(margin > 0, margin)


def _stays_on_top(pb, plane: int, top: int, limits: RobotLimits, top_height: float) -> LabelResult:
    """After ``stay_time_s``: not touching the ground, not tipped; margin from tilt and clearance."""
    _step(pb, _steps(limits, limits.stay_time_s))
    tilt = _tilt(pb, top)
    lo, _hi = _aabb(pb, top)
    on_ground = _touching(pb, top, plane)
    ok = (not on_ground) and tilt < limits.stay_max_tilt_rad
    margin = min(1.0 - tilt / limits.stay_max_tilt_rad, (lo[2] - 0.003) / max(top_height, 1e-3))
    return _result(ok, margin)


def experiment_stackable(spec: ObjectSpec, limits: RobotLimits) -> LabelResult:
    """A copy dropped on top, ``stack_offset_fraction`` off-centre, stays there."""
    with physics_world(limits) as (pb, plane):
        bottom = _settled_object(pb, spec, limits)
        lo, hi = _aabb(pb, bottom.body)
        com = _com(pb, bottom.body)
        top = create_body(pb, spec, plan=bottom.plan)
        place_on_ground(pb, top.body)
        tlo, thi = _aabb(pb, top.body)
        tcom = _com(pb, top.body)
        x = com[0] + limits.stack_offset_fraction * (hi[0] - lo[0])
        z = hi[2] + (tcom[2] - tlo[2]) + 0.01
        pb.resetBasePositionAndOrientation(top.body, [x, com[1], z], pb.getBasePositionAndOrientation(top.body)[1])
        return _stays_on_top(pb, plane, top.body, limits, thi[2] - tlo[2])


def experiment_supportable(spec: ObjectSpec, limits: RobotLimits) -> LabelResult:
    """A ``support_box_half_extents_m`` box of ``support_box_mass_kg`` placed on top (slightly off-centre) stays."""
    with physics_world(limits) as (pb, plane):
        obj = _settled_object(pb, spec, limits)
        _lo, hi = _aabb(pb, obj.body)
        com = _com(pb, obj.body)
        half = limits.support_box_half_extents_m
        probe = _box_body(pb, half, limits.support_box_mass_kg,
                          [com[0] + limits.support_offset_m, com[1], hi[2] + half[2] + 0.01], 0.5)
        return _stays_on_top(pb, plane, probe, limits, 2 * half[2])


def _enclosed(pb, obj: int, point, reach: float, directions: int = 8) -> bool:
    """Horizontal rays from ``point`` hit the object in every direction: walls all around."""
    starts, ends = [], []
    for k in range(directions):
        a = 2 * math.pi * k / directions
        starts.append(list(point))
        ends.append([point[0] + reach * math.cos(a), point[1] + reach * math.sin(a), point[2]])
    hits = pb.rayTestBatch(starts, ends, collisionFilterMask=1)
    return all(h[0] == obj for h in hits)


def experiment_containable(spec: ObjectSpec, limits: RobotLimits) -> LabelResult:
    """Marbles dropped on a grid over the (held) object end below its rim, touching it, walled in all round."""
    with physics_world(limits) as (pb, plane):
        obj = _settled_object(pb, spec, limits)
        pos, orn = pb.getBasePositionAndOrientation(obj.body)
        pb.createConstraint(obj.body, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos, childFrameOrientation=orn)
        for link in range(-1, pb.getNumJoints(obj.body)):
            pb.setCollisionFilterGroupMask(obj.body, link, 1, 3)
        pb.setCollisionFilterGroupMask(plane, -1, 1, 3)
        lo, hi = _aabb(pb, obj.body)
        com = _com(pb, obj.body)
        r = limits.contain_ball_diameter_m / 2
        ball_col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=r)
        n = limits.contain_grid
        offsets = np.linspace(-0.5, 0.5, n) * limits.contain_grid_fraction
        balls = []
        for ox in offsets:
            for oy in offsets:
                b = pb.createMultiBody(0.005, ball_col, -1,
                                       [com[0] + ox * (hi[0] - lo[0]), com[1] + oy * (hi[1] - lo[1]), hi[2] + 0.02])
                pb.changeDynamics(b, -1, lateralFriction=0.5, restitution=0.2, rollingFriction=0.00002)
                # marbles ignore each other (group 2, mask 1), so each one is an independent trial
                pb.setCollisionFilterGroupMask(b, -1, 2, 1)
                balls.append(b)
        _step(pb, _steps(limits, limits.contain_settle_s))
        reach = float(np.linalg.norm(hi - lo))
        held = 0
        for b in balls:
            p = pb.getBasePositionAndOrientation(b)[0]
            if (p[2] < hi[2] - 0.5 * r and _touching(pb, b, obj.body) and not _touching(pb, b, plane)
                    and _enclosed(pb, obj.body, p, reach)):
                held += 1
    return _result(held >= limits.contain_min_balls, (held - limits.contain_min_balls + 0.5) / (n * n))


def experiment_openable(spec: ObjectSpec, limits: RobotLimits) -> LabelResult:
    """``open_force_n`` at the handle along the opening direction opens > ``open_min_fraction`` of the range."""
    with physics_world(limits) as (pb, _plane):
        obj = _settled_object(pb, spec, limits)
        plan = obj.plan
        if plan.open_joint is None or plan.handle_link is None:
            return _result(False, -1.0)
        link, joint = plan.handle_link, plan.open_joint
        lower, upper = plan.links[joint].limits
        for _ in range(_steps(limits, limits.open_time_s)):
            st = pb.getLinkState(obj.body, link, computeForwardKinematics=1)
            frame_pos, frame_orn = np.asarray(st[4]), st[5]
            rot = np.asarray(pb.getMatrixFromQuaternion(frame_orn)).reshape(3, 3)
            force = rot @ np.asarray(plan.open_direction) * limits.open_force_n
            point = frame_pos + rot @ np.asarray(plan.handle_pos)
            pb.applyExternalForce(obj.body, link, force.tolist(), point.tolist(), pb.WORLD_FRAME)
            pb.stepSimulation()
        q = pb.getJointState(obj.body, joint)[0]
    fraction = (q - lower) / max(upper - lower, 1e-9)
    return _result(fraction > limits.open_min_fraction, fraction - limits.open_min_fraction)


_WHEEL_MASS_KG = 0.1


def _axle_x(limits: RobotLimits) -> float:
    """Axles sit half a wheel radius inside the chassis ends (so the wheelbase is 2 × this)."""
    return limits.rover_half_extents_m[0] - limits.rover_wheel_radius_m * 0.5


def _rover(pb, limits: RobotLimits, x: float, y: float) -> tuple[int, list[int]]:
    """A four-wheel-drive rover: a box chassis whose floor sits ``rover_ground_clearance_m`` up, cylinder wheels.

    Why the clearance matters: a chassis centred on the axles left 1.5 cm under it, so the
    rover high-centred on any crest steeper than ~17° and caught on slabs ≥ 3 cm and most stairs.
    """
    r = limits.rover_wheel_radius_m
    hx, hy, hz = limits.rover_half_extents_m
    chassis_z = limits.rover_ground_clearance_m + hz  # chassis centre height with the wheels on the ground
    chassis = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[hx, hy, hz])
    wheel_orn = pb.getQuaternionFromEuler([math.pi / 2, 0, 0])
    wheel = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=r, height=0.03, collisionFrameOrientation=wheel_orn)
    # wheels just outside the chassis sides; links 0, 1 rear, 2, 3 front
    positions = [[sx * _axle_x(limits), sy * (hy + 0.02), r - chassis_z] for sx in (-1, 1) for sy in (-1, 1)]
    body = pb.createMultiBody(
        limits.rover_mass_kg, chassis, -1, [x, y, chassis_z + 0.003],
        linkMasses=[_WHEEL_MASS_KG] * 4, linkCollisionShapeIndices=[wheel] * 4, linkVisualShapeIndices=[-1] * 4,
        linkPositions=positions, linkOrientations=[[0, 0, 0, 1]] * 4,
        linkInertialFramePositions=[[0, 0, 0]] * 4, linkInertialFrameOrientations=[[0, 0, 0, 1]] * 4,
        linkParentIndices=[0] * 4, linkJointTypes=[pb.JOINT_REVOLUTE] * 4, linkJointAxis=[[0, 1, 0]] * 4)
    for j in range(4):
        pb.changeDynamics(body, j, lateralFriction=limits.rover_wheel_friction, rollingFriction=0.0,
                          spinningFriction=0.0)
    pb.changeDynamics(body, -1, lateralFriction=0.3)
    return body, list(range(4))


def rover_max_slope_rad(limits: RobotLimits, surface_friction: float) -> float:
    """The steepest incline (longer than the wheelbase) the rover climbs: min(traction, torque, breakover).

    Traction: all four wheels drive, so tan θ ≤ μ (μ = tyre × surface, bullet's product rule).
    Torque: 4 τ / r ≥ m g sin θ. Breakover: a crest of angle θ between the axles touches a
    flat chassis floor at clearance c over wheelbase b when θ > 2 atan(2 c / b). A slope
    shorter than the wheelbase is easier (one axle still pushes or pulls from the flat), so
    there only the breakover binds. The traversable experiment agrees with this to ±2°.
    """
    r = limits.rover_wheel_radius_m
    m = limits.rover_mass_kg + 4 * _WHEEL_MASS_KG
    traction = math.atan(limits.rover_wheel_friction * surface_friction)
    sin_torque = 4 * limits.rover_wheel_torque_nm / r / (m * 9.81)
    torque = math.asin(sin_torque) if sin_torque < 1 else math.pi / 2
    breakover = 2 * math.atan(limits.rover_ground_clearance_m / _axle_x(limits))
    return min(traction, torque, breakover)


class TraverseRun(NamedTuple):
    """What the rover did: the facts the label is made of (kept for diagnosis and tests)."""

    carried: bool  # a wheel rolled on the object's top (contact normal within 60° of vertical)
    object_height_m: float  # lower than the chassis floor ⇒ the rover is over it even between its wheels
    passed: bool  # the rover's rear wheels got past the object's far end
    progress: float  # fraction of the start → goal distance covered
    max_tilt_rad: float
    object_motion_m: float
    chassis_contact: bool  # the chassis touched the object (informative only)
    sim_time_s: float


def traverse_run(spec: ObjectSpec, limits: RobotLimits) -> TraverseRun:
    """Drive the rover straight along +x over the object's centre line and record what happened."""
    with physics_world(limits) as (pb, _plane):
        obj = _settled_object(pb, spec, limits)
        lo, hi = _aabb(pb, obj.body)
        start_obj = _com(pb, obj.body)
        hx = limits.rover_half_extents_m[0]
        r = limits.rover_wheel_radius_m
        start_x = lo[0] - hx - r - 0.05  # the front tyres start 7 cm short of the object
        goal_x = hi[0] + hx + r  # the rear tyres are past its far end
        rover, wheels = _rover(pb, limits, start_x, float(start_obj[1]))
        omega = limits.rover_speed_mps / r
        for j in wheels:
            pb.setJointMotorControl2(rover, j, pb.VELOCITY_CONTROL, targetVelocity=omega,
                                     force=limits.rover_wheel_torque_nm)
        budget = min(limits.traverse_max_time_s, (goal_x - start_x) / limits.rover_speed_mps * 2.0 + 1.0)
        check_every = 8
        stall_checks = _steps(limits, limits.traverse_stall_time_s) // check_every
        carried = chassis = False
        max_tilt, x, best_x, since_best = 0.0, start_x, start_x, 0
        k = 0
        for k in range(_steps(limits, budget)):
            pb.stepSimulation()
            if k % check_every:
                continue
            for c in pb.getContactPoints(bodyA=rover, bodyB=obj.body):
                # c[3]: rover link (-1 chassis), c[7]: normal on the object pointing at the rover, c[9]: force
                if c[3] >= 0 and c[7][2] > 0.5 and c[9] > 0:
                    carried = True
                elif c[3] < 0:
                    chassis = True
            max_tilt = max(max_tilt, _tilt(pb, rover))
            x = float(_com(pb, rover)[0])
            if x >= goal_x or max_tilt > limits.rover_max_tilt_rad:
                break
            if x > best_x + 0.01:
                best_x, since_best = x, 0
            else:
                since_best += 1
                if since_best > stall_checks:
                    break  # stuck: wheels spin or stall, nothing will change
        moved = float(np.linalg.norm(_com(pb, obj.body) - start_obj))
    return TraverseRun(carried=carried, object_height_m=float(hi[2] - lo[2]), passed=bool(x >= goal_x),
                       progress=float((x - start_x) / (goal_x - start_x)),
                       max_tilt_rad=max_tilt, object_motion_m=moved, chassis_contact=chassis,
                       sim_time_s=(k + 1) * limits.time_step_s)


def experiment_traversable(spec: ObjectSpec, limits: RobotLimits) -> LabelResult:
    """The rover gets over it: past it, < 45° tilt, the object moves < 5 cm, and the rover went *over* it.

    Over = a wheel rolled on its top, or the whole object is lower than the chassis floor (it
    passed between the wheels). Driving *under* a table (wheels touch only the legs' sides) or
    shoving the object ahead is not driving over it. Getting stuck (a crest, step or slope
    beyond the rover's limits, see :func:`rover_max_slope_rad`) shows as progress < 1.
    """
    run = traverse_run(spec, limits)
    over = run.carried or run.object_height_m < limits.rover_ground_clearance_m
    margin = min(1.0 - run.object_motion_m / limits.traverse_max_object_motion_m,
                 1.0 - run.max_tilt_rad / limits.rover_max_tilt_rad)
    if not run.passed:
        margin = min(margin, run.progress - 1.0)
    if not over:  # how much lower it would have to be for the rover to be over it
        margin = min(margin, limits.rover_ground_clearance_m / max(run.object_height_m, 1e-6) - 1.0)
    return _result(run.passed and over and margin > 0, margin)


LabelTest = Callable[[ObjectSpec, RobotLimits], LabelResult]

# The registry: affordance name → experiment. Look-ups by name let the oracle answer
# affordances nobody asked for before, as long as a test for them exists here.
LABEL_TESTS: dict[str, LabelTest] = {
    "graspable": experiment_graspable,
    "movable": experiment_movable,
    "stackable": experiment_stackable,
    "supportable": experiment_supportable,
    "liftable": experiment_liftable,
    "rollable": experiment_rollable,
    "openable": experiment_openable,
    "containable": experiment_containable,
    "traversable": experiment_traversable,
}


def register_label_test(name: str, test: LabelTest, replace: bool = False) -> None:
    """Add a new affordance experiment (snake_case name) to :data:`LABEL_TESTS`."""
    from ..vocabulary import check_name

    check_name(name)
    if name in LABEL_TESTS and not replace:
        raise ValueError(f"a label test for {name!r} already exists (pass replace=True to override)")
    LABEL_TESTS[name] = test


def label_object(spec: ObjectSpec, affordance: str, limits: RobotLimits | None = None) -> LabelResult:
    """Run the named experiment on one object; unknown names raise ValueError listing the known ones."""
    test = LABEL_TESTS.get(affordance)
    if test is None:
        known = ", ".join(sorted(LABEL_TESTS))
        raise ValueError(f"no physics label test for affordance {affordance!r}; known: {known}")
    return test(spec, limits or RobotLimits())


def label_all(spec: ObjectSpec, affordances, limits: RobotLimits | None = None) -> dict[str, LabelResult]:
    limits = limits or RobotLimits()
    return {a: label_object(spec, a, limits) for a in affordances}
