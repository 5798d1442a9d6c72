"""Cartesian impedance control of one arm at the 100 Hz control rate, with enforced safety limits.

tau = J^T F + N(q) tau_null + bias(q, qd), with F = K e - D v clipped to the force limit,
N the Jacobian null-space projector and bias MuJoCo's gravity + Coriolis terms. The command
is first clamped to the workspace box (its floor raised to the task's, see Task.floor_z) and
rate-limited to the maximum TCP speed; every intervention is counted and reported. `halt` is the
safety reflex: the arm holds where it is and ignores commands until the next reset.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim import linalg, panda
from sim.geometry import norm, rotation_error, rotvec_to_matrix


def as_slice(index: np.ndarray) -> slice | np.ndarray:
    """A run of consecutive indices as the slice that reads the same elements (a view, not a
    fancy-index copy)."""
    index = np.asarray(index)
    if (
        index.ndim == 1
        and index.size
        and np.array_equal(index, np.arange(index[0], index[0] + index.size))
    ):
        return slice(int(index[0]), int(index[0]) + index.size)
    return index


def hand_bodies(model: mujoco.MjModel, prefix: str) -> np.ndarray:
    """Ids of the hand body and all its descendants (fingers, held tool)."""
    hand = model.body(f"{prefix}hand").id
    ids = [hand]
    for body in range(model.nbody):
        parent = body
        while parent not in (0, hand):
            parent = model.body_parentid[parent]
        if parent == hand and body != hand:
            ids.append(body)
    return np.array(ids)


@dataclass(frozen=True)
class ImpedanceGains:
    translational: float = 800.0  # N/m
    rotational: float = 40.0  # N*m/rad
    damping_ratio: float = 1.0
    effective_mass: float = 2.0  # kg, for the translational damping 2*zeta*sqrt(K*m)
    effective_inertia: float = 0.05  # kg*m^2, for the rotational damping
    nullspace_stiffness: float = 2.0
    nullspace_damping: float = 1.0


@dataclass(frozen=True)
class SafetyLimits:
    workspace_low: tuple[float, float, float] = (0.2, -0.45, -0.02)
    workspace_high: tuple[float, float, float] = (0.8, 0.45, 0.7)
    max_speed: float = 0.25  # m/s of the commanded TCP target
    max_angular_speed: float = 1.5  # rad/s
    max_force: float = 60.0  # N, commanded Cartesian force
    max_torque: float = 8.0  # N*m, commanded Cartesian moment
    # A true contact force above this stops the arm for the rest of the episode (a safety stop). Far
    # above what the experts press (mean peaks 5-15 N) and above every task's damage limit
    # (25-40 N), so it never decides a task's outcome; it bounds what a runaway policy does after
    # the damage, as a real arm's collision reflex does.
    reflex_force: float = 100.0  # N
    # Approach guard (CartesianImpedanceController._guard_approach), on with approach_guard: while
    # the hand, its fingers and held tool touch nothing, the target may lead the TCP towards a
    # surface nearer than approach_zone only by the lead that drives the impedance at approach_speed
    # (lead = D v / K); within braking_distance of the surface that is approach_speed, from there it
    # rises linearly to max_speed at approach_zone. A rigid impact scales with the speed: a plunge
    # at max_speed hit a panel, a door, a box or the table with 200-420 N for a tick, with the guard
    # every task stays under 100 N. On by default, in collection as in deployment: the experts move
    # towards objects within the zone faster than it allows, so their demonstrations with it differ
    # from those without it (fdl bench guard; a dataset records which controller made it).
    approach_guard: bool = True
    approach_speed: float = 0.06  # m/s
    braking_distance: float = 0.03  # m
    approach_zone: float = 0.08  # m


@dataclass
class SafetyReport:
    """Counts of control ticks in which each limit was active."""

    workspace: int = 0
    speed: int = 0
    force: int = 0
    approach: int = 0

    def as_dict(self) -> dict[str, int]:
        return {
            "workspace": self.workspace,
            "speed": self.speed,
            "force": self.force,
            "approach": self.approach,
        }


@dataclass
class ArmHandles:
    """Indices of one arm inside the MuJoCo model."""

    prefix: str
    site: int
    qpos: np.ndarray  # (7,) qpos addresses of the arm joints
    dof: np.ndarray  # (7,) dof addresses
    motors: np.ndarray  # (7,) actuator ids
    fingers: np.ndarray  # (2,) finger actuator ids
    finger_qpos: np.ndarray  # (2,) qpos addresses of the finger joints
    base_pos: np.ndarray  # (3,) world position of the arm base
    base_rot: np.ndarray  # (3, 3) world rotation of the arm base

    @classmethod
    def find(cls, model: mujoco.MjModel, prefix: str) -> ArmHandles:
        joints = [model.joint(f"{prefix}j{i + 1}") for i in range(panda.N_JOINTS)]
        fingers = [model.joint(f"{prefix}finger_{s}") for s in ("left", "right")]
        base = model.body(f"{prefix}base")
        quat = base.quat
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, quat)
        return cls(
            prefix=prefix,
            site=model.site(f"{prefix}tcp").id,
            qpos=np.array([j.qposadr[0] for j in joints]),
            dof=np.array([j.dofadr[0] for j in joints]),
            motors=np.array(
                [model.actuator(f"{prefix}m{i + 1}").id for i in range(panda.N_JOINTS)]
            ),
            fingers=np.array([model.actuator(f"{prefix}{s}_finger").id for s in ("left", "right")]),
            finger_qpos=np.array([j.qposadr[0] for j in fingers]),
            base_pos=base.pos.copy(),
            base_rot=rot.reshape(3, 3),
        )

    @property
    def world_frame(self) -> bool:
        """Whether the base frame is the world frame (the base at the origin, not rotated).

        Then a change of frame r^T v is v + 0.0, to the bit: BLAS's product with the identity adds
        zeros (a -0.0 becomes +0.0), nothing else."""
        return bool(np.array_equal(self.base_rot, np.eye(3)) and not self.base_pos.any())


@dataclass
class CartesianImpedanceController:
    """Tracks an absolute TCP pose command (arm base frame) + gripper opening in [0, 1]."""

    arm: ArmHandles
    gains: ImpedanceGains = field(default_factory=ImpedanceGains)
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    control_dt: float = 0.01
    report: SafetyReport = field(default_factory=SafetyReport)

    def __post_init__(self):
        g, lim = self.gains, self.limits
        self._kd_t = 2 * g.damping_ratio * np.sqrt(g.translational * g.effective_mass)
        self._kd_r = 2 * g.damping_ratio * np.sqrt(g.rotational * g.effective_inertia)
        self._jacp = self._jacr = None
        self.jac = np.zeros((6, panda.N_JOINTS))
        self.pos, self.rot = np.zeros(3), np.eye(3)
        self.minv_jt = np.zeros((panda.N_JOINTS, 6))
        self._target_pos = None
        self._target_rot = None
        self._gripper = 0.0
        self._held: tuple[np.ndarray, np.ndarray, float] | None = None
        self._q_null = np.array(panda.READY_Q)
        # Constants of the per-tick arithmetic, built once (the same values the
        # expressions would build).
        self._workspace_low = np.array(lim.workspace_low, float)
        self._workspace_high = np.array(lim.workspace_high, float)
        self._max_step = lim.max_speed * self.control_dt
        self._max_rot_step = lim.max_angular_speed * self.control_dt
        self._regularizer = 1e-6 * np.eye(6)
        self._eye = np.eye(panda.N_JOINTS)
        self._low, self._high = (
            tuple(self._workspace_low.tolist()),
            tuple(self._workspace_high.tolist()),
        )
        arm = self.arm
        self._dof, self._qpos = as_slice(arm.dof), as_slice(arm.qpos)
        self._motors, self._fingers = as_slice(arm.motors), as_slice(arm.fingers)
        self._world_frame = arm.world_frame
        # s: the target lead that drives the TCP at 1 m/s
        self._lead_per_speed = self._kd_t / g.translational
        self._model: mujoco.MjModel | None = None
        self._fromto = np.zeros(6)  # mj_geomDistance's nearest points, geom1's then geom2's

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Start tracking from the current TCP pose and posture."""
        if (
            self.limits.approach_guard and self._model is not model
        ):  # the pairs the approach guard measures
            self._model, self._guard_pairs, self._bounds = model, *self._approach_pairs(model)
        # One (6, nv) site Jacobian: mj_jacSite writes its translational and
        # rotational rows in place.
        self._jac_full = np.zeros((6, model.nv))
        self._jacp, self._jacr = self._jac_full[:3], self._jac_full[3:]
        self._minv_jt_full = np.zeros((6, model.nv))
        self.sense(model, data)
        self._target_pos, self._target_rot = self.pos.copy(), self.rot.copy()
        self._q_null = data.qpos[self.arm.qpos].copy()
        self._held = None
        self.report = SafetyReport()

    def _approach_pairs(
        self, model: mujoco.MjModel
    ) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray]:
        """(hand geom ids (P,), other geom ids (P,)): every pair of a hand, finger or held-tool geom
        of this arm and a geom it can collide with, and the pairs' bounding-sphere
        radii summed (P,)."""
        on_hand = np.isin(model.geom_bodyid, hand_bodies(model, self.arm.prefix))
        hand = np.flatnonzero(on_hand & ((model.geom_contype != 0) | (model.geom_conaffinity != 0)))
        pairs = [
            (h, g)
            for h in hand.tolist()
            for g in np.flatnonzero(~on_hand).tolist()
            if model.geom_contype[h] & model.geom_conaffinity[g]
            or model.geom_contype[g] & model.geom_conaffinity[h]
        ]
        h, g = (
            (np.array(ids, int) for ids in zip(*pairs, strict=True))
            if pairs
            else (np.zeros(0, int),) * 2
        )
        return (h, g), model.geom_rbound[h] + model.geom_rbound[g]

    def halt(self) -> None:
        """The safety reflex: from now on hold the current TCP pose and gripper command,
        ignoring commands."""
        self._target_pos, self._target_rot = self.pos.copy(), self.rot.copy()
        self._held = (self.pos.copy(), self.rot.copy(), self._gripper)

    @property
    def halted(self) -> bool:
        return self._held is not None

    def sense(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Read the arm's kinematic state once per tick (after mj_step): TCP pose and Jacobian.

        Sets `pos` (3,) and `rot` (3, 3) in the arm base frame, `jac` (6, 7) in the world frame and
        `minv_jt` = M^-1 J^T (7, 6); the controller and the wrench estimator share them.
        """
        arm, dof = self.arm, self._dof
        mujoco.mj_jacSite(model, data, self._jacp, self._jacr, arm.site)
        # The layouts numpy gives [:, index] (F order) and [:, index].T (C order): BLAS's
        # rounding depends on them.
        self.jac = np.asfortranarray(self._jac_full[:, dof])
        r, offset = arm.base_rot, data.site_xpos[arm.site] - arm.base_pos
        if self._world_frame:
            self.pos, self.rot = offset + 0.0, data.site_xmat[arm.site].reshape(3, 3) + 0.0
        else:
            self.pos, self.rot = r.T @ offset, r.T @ data.site_xmat[arm.site].reshape(3, 3)
        # M^-1 J^T from MuJoCo's own factorization of the inertia (the arm's block of M is decoupled
        # from the objects', so solving over all dofs and keeping the arm's is exact).
        mujoco.mj_solveM(model, data, self._minv_jt_full, self._jac_full)
        self.minv_jt = np.ascontiguousarray(self._minv_jt_full[:, dof].T)

    def _limit(self, pos: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        (x, y, z), low, high = pos.tolist(), self._low, self._high
        if low[0] <= x <= high[0] and low[1] <= y <= high[1] and low[2] <= z <= high[2]:
            clamped = pos.copy()
        else:
            # np.clip's values
            clamped = np.minimum(np.maximum(pos, self._workspace_low), self._workspace_high)
            self.report.workspace += 1
        step = clamped - self._target_pos
        max_step, max_rot_step = self._max_step, self._max_rot_step
        dist = norm(step)
        if rot.tobytes() == self._target_rot.tobytes():
            # Holding the tracked rotation: its step rotation_error(R, R) is rounding (~1e-16 rad),
            # never above the limit, and the rotation is kept as it is.
            if dist > max_step:
                self.report.speed += 1
                clamped = self._target_pos + step * (max_step / dist)
            return clamped, rot
        rot_step = rotation_error(rot, self._target_rot)
        angle = norm(rot_step)
        if dist > max_step or angle > max_rot_step:
            self.report.speed += 1
        if dist > max_step:
            clamped = self._target_pos + step * (max_step / dist)
        if angle > max_rot_step:
            rot = rotvec_to_matrix(rot_step * (max_rot_step / angle)) @ self._target_rot
        return clamped, rot

    def _guard_approach(self, data: mujoco.MjData, target: np.ndarray) -> np.ndarray:
        """The target (3,) with its lead over the TCP towards each surface nearer than approach_zone
        capped (SafetyLimits: approach guard). Distances are MuJoCo's (mj_geomDistance) between the
        hand's geoms and every geom they can collide with; while any of them touches, the guard is
        off: pressing is the task's."""
        lim, (hand, other) = self.limits, self._guard_pairs
        lead = target - self.pos
        if norm(lead) <= self._lead_per_speed * lim.approach_speed or not hand.size:
            return target  # no lead that could be too fast
        zone = lim.approach_zone
        near = (
            np.linalg.norm(data.geom_xpos[hand] - data.geom_xpos[other], axis=1) - self._bounds
            < zone
        )
        towards, speeds = [], []
        for g1, g2 in zip(hand[near].tolist(), other[near].tolist(), strict=True):
            dist = mujoco.mj_geomDistance(self._model, data, g1, g2, zone, self._fromto)
            if dist <= 0.0:
                return target
            if dist < zone:
                ramp = (dist - lim.braking_distance) / (zone - lim.braking_distance)
                speeds.append(
                    lim.approach_speed
                    + (lim.max_speed - lim.approach_speed) * min(max(ramp, 0.0), 1.0)
                )
                towards.append((self._fromto[3:] - self._fromto[:3]) / dist)
        capped = False
        for speed, normal in sorted(zip(speeds, towards, strict=True), key=lambda pair: pair[0]):
            normal = normal @ self.arm.base_rot  # world -> base frame
            excess = float(lead @ normal) - self._lead_per_speed * speed
            if excess > 0.0:
                lead = lead - excess * normal
                capped = True
        if not capped:
            return target
        self.report.approach += 1
        # the TCP may sit just outside the workspace box (a press below the floor): the
        # guarded target stays inside
        return np.clip(self.pos + lead, self._workspace_low, self._workspace_high)

    def compute(
        self, data: mujoco.MjData, pos: np.ndarray, rot: np.ndarray, gripper: float
    ) -> None:
        """Write joint torques and finger targets for one control tick into
        data.ctrl (after `sense`)."""
        if self._held is not None:
            pos, rot, gripper = self._held
        self._gripper = gripper
        target_pos, self._target_rot = self._limit(np.asarray(pos, float), np.asarray(rot, float))
        guarded = self.limits.approach_guard and self._held is None
        self._target_pos = self._guard_approach(data, target_pos) if guarded else target_pos
        r, g, jac, lim = self.arm.base_rot, self.gains, self.jac, self.limits
        qd = data.qvel[self._dof]
        twist = jac @ qd
        wrench = np.empty(6)
        force, moment = wrench[:3], wrench[3:]
        np.subtract(
            r @ (g.translational * (self._target_pos - self.pos)), self._kd_t * twist[:3], out=force
        )
        np.subtract(
            g.rotational * (r @ rotation_error(self._target_rot, self.rot)),
            self._kd_r * twist[3:],
            out=moment,
        )
        f_norm, m_norm = norm(force), norm(moment)
        if f_norm > lim.max_force or m_norm > lim.max_torque:
            self.report.force += 1
        if f_norm > lim.max_force:
            force *= lim.max_force / f_norm
        if m_norm > lim.max_torque:
            moment *= lim.max_torque / m_norm
        q = data.qpos[self._qpos]
        # Dynamically consistent null-space projector N = I - J^T (Lambda J M^-1): posture torques
        # then cause no TCP acceleration, so the posture term cannot bias Cartesian tracking.
        op_inertia = linalg.inv(jac @ self.minv_jt + self._regularizer)  # Lambda
        null = self._eye - jac.T @ op_inertia @ self.minv_jt.T
        tau_null = null @ (g.nullspace_stiffness * (self._q_null - q) - g.nullspace_damping * qd)
        # MuJoCo clamps to the limits
        data.ctrl[self._motors] = jac.T @ wrench + tau_null + data.qfrc_bias[self._dof]
        opening = float(gripper)  # np.clip(gripper, 0, 1) for a finite opening
        opening = opening if opening > 0.0 else 0.0
        data.ctrl[self._fingers] = (opening if opening < 1.0 else 1.0) * panda.FINGER_TRAVEL

    @property
    def target(self) -> tuple[np.ndarray, np.ndarray]:
        """The safety-limited pose target actually tracked in the last tick (base frame)."""
        return self._target_pos.copy(), self._target_rot.copy()
