"""The simulated robot cell: 1 kHz physics, 100 Hz impedance control, wrench
estimates, 30 Hz cameras.

One `step` is one control tick (10 ms). Poses, commands and wrenches are per arm, in that
arm's base frame, with a leading arm axis A.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from sim import panda
from sim.cameras import CameraRig
from sim.controller import (
    ArmHandles,
    CartesianImpedanceController,
    ImpedanceGains,
    SafetyLimits,
    as_slice,
)
from sim.geometry import max_force_norm, rotation_error
from sim.scene import build_mjcf
from sim.tasks import REGISTRY, Task, make_task
from sim.wrench import ContactWrenchTruth, WrenchEstimator, WrenchNoise

CONTROL_HZ = 100
PHYSICS_HZ = 1000
IMAGE_HZ = 30
_BADQACC = int(mujoco.mjtWarning.mjWARN_BADQACC)
# a commanded rotation's allowed error from orthonormality (float32 policies reach ~1e-6)
ROTATION_TOL = 1e-4


@dataclass(frozen=True)
class CameraConfig:
    enabled: bool = True
    height: int = 96
    width: int = 96
    rate_hz: float = IMAGE_HZ


@dataclass(frozen=True)
class EnvConfig:
    cameras: CameraConfig = field(default_factory=CameraConfig)
    gains: ImpedanceGains = field(default_factory=ImpedanceGains)
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    wrench_noise: WrenchNoise = field(default_factory=WrenchNoise)
    settle_s: float = 0.15  # physics run with the controller holding the start pose before t = 0


# rotation stacks (their bytes) that Command._plainly_valid accepted
_PLAIN_ROTATIONS: set[bytes] = set()


@dataclass
class Command:
    """Absolute TCP pose targets in each arm's base frame and gripper openings in [0, 1]."""

    pos: np.ndarray  # (A, 3)
    rot: np.ndarray  # (A, 3, 3)
    gripper: np.ndarray  # (A,)

    @classmethod
    def single(cls, pos, rot, gripper: float) -> Command:
        return cls(
            np.asarray(pos, float)[None], np.asarray(rot, float)[None], np.array([float(gripper)])
        )

    def validate(self, n_arms: int) -> None:
        if not self._plainly_valid(n_arms):
            self._check(n_arms)

    def _plainly_valid(self, n_arms: int) -> bool:
        """A quick acceptance of the common command (float arrays, finite, rotations far
        inside ROTATION_TOL).

        Never accepts what `_check` rejects: anything it does not accept plainly
        goes through `_check`.
        """
        pos, rot, gripper = self.pos, self.rot, self.gripper
        if not (
            type(pos) is np.ndarray
            and type(rot) is np.ndarray
            and type(gripper) is np.ndarray
            and pos.dtype == np.float64
            and rot.dtype == np.float64
            and gripper.dtype == np.float64
            and pos.shape == (n_arms, 3)
            and rot.shape == (n_arms, 3, 3)
            and gripper.shape == (n_arms,)
        ):
            return False
        if not math.isfinite(
            sum(pos.ravel().tolist()) + sum(gripper.tolist())
        ):  # finite sum: finite entries
            return False
        key = rot.tobytes()
        if key in _PLAIN_ROTATIONS:
            return True
        values = rot.ravel().tolist()
        if not math.isfinite(sum(values)):
            return False
        bound = 0.5 * ROTATION_TOL  # far from the tolerance: rounding cannot decide
        for k in range(0, 9 * n_arms, 9):
            a, b, c, d, e, f, g, h, i = values[k : k + 9]
            if (
                max(
                    abs(a * a + d * d + g * g - 1.0),
                    abs(b * b + e * e + h * h - 1.0),
                    abs(c * c + f * f + i * i - 1.0),
                    abs(a * b + d * e + g * h),
                    abs(a * c + d * f + g * i),
                    abs(b * c + e * f + h * i),
                )
                > bound
            ):
                return False
            if abs(a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) - 1.0) > bound:
                return False
        if len(_PLAIN_ROTATIONS) >= 256:
            _PLAIN_ROTATIONS.clear()
        _PLAIN_ROTATIONS.add(key)
        return True

    def _check(self, n_arms: int) -> None:
        shapes = {"pos": (n_arms, 3), "rot": (n_arms, 3, 3), "gripper": (n_arms,)}
        for key, shape in shapes.items():
            value = np.asarray(getattr(self, key))
            if value.shape != shape:
                raise ValueError(
                    f"command.{key} has shape {value.shape}, expected {shape} for {n_arms} arm(s)"
                )
            if not np.all(np.isfinite(value)):
                raise ValueError(f"command.{key} contains NaN or inf: {value}")
        rot = np.asarray(self.rot, float)
        orthogonality = np.abs(np.swapaxes(rot, -1, -2) @ rot - np.eye(3)).max(axis=(-2, -1))
        det = np.linalg.det(rot)
        for a in range(n_arms):
            if orthogonality[a] > ROTATION_TOL or abs(det[a] - 1.0) > ROTATION_TOL:
                raise ValueError(
                    f"command.rot[{a}] is not a rotation matrix (needs R^T R = I and det R = +1 "
                    f"within {ROTATION_TOL}; max |R^T R - I| = {orthogonality[a]:.3g}, det R = "
                    f"{det[a]:.3g}): {rot[a].tolist()}"
                )


class Env:
    """A task in the robot cell. `reset(seed)` draws a new episode;
    `step(command)` advances 10 ms."""

    def __init__(self, task: Task, seed: int = 0, config: EnvConfig | None = None):
        self.task, self.config, self.seed = task, config or EnvConfig(), seed
        mjcf = build_mjcf(task.arms, task.fragment(), task.name)
        self.model = compile_model(mjcf)
        self.data = mujoco.MjData(self.model)
        task.bind(self.model)
        self.arms = [ArmHandles.find(self.model, arm.prefix) for arm in task.arms]
        self._rng = np.random.default_rng(seed)
        self.controllers = [
            CartesianImpedanceController(
                arm, self.config.gains, self._arm_limits(arm), 1.0 / CONTROL_HZ
            )
            for arm in self.arms
        ]
        self.estimators = [
            WrenchEstimator(arm, self.config.wrench_noise, self._rng) for arm in self.arms
        ]
        self.truths = [ContactWrenchTruth(self.model, arm) for arm in self.arms]
        cam = self.config.cameras
        self.camera_names = _camera_names(task)
        self.cameras = (
            CameraRig(
                self.model,
                self.camera_names,
                cam.height,
                cam.width,
                cam.rate_hz,
                CONTROL_HZ,
                reuse_key=mjcf,
            )
            if cam.enabled
            else None
        )
        self.tick = 0
        self._substeps = PHYSICS_HZ // CONTROL_HZ
        self._true_wrench = np.zeros((len(self.arms), 6))
        self._safety_stop = False
        # Where each per-arm stream lies in MuJoCo's arrays, for all arms at once (_read).
        self._motors = _arm_index([arm.motors for arm in self.arms])
        self._qpos = _arm_index([arm.qpos for arm in self.arms])
        self._dof = _arm_index([arm.dof for arm in self.arms])
        self._finger_qpos = _arm_index([arm.finger_qpos for arm in self.arms])
        self._warnings = self.data.warning.number  # a live view of MuJoCo's warning counters

    def _arm_limits(self, arm: ArmHandles) -> SafetyLimits:
        """The configured limits with the workspace floor raised to the task's floor (in this
        arm's base frame)."""
        low = self.config.limits.workspace_low
        floor = max(low[2], self.task.floor_z - float(arm.base_pos[2]))
        return self.task.arm_limits(
            arm.prefix, replace(self.config.limits, workspace_low=(low[0], low[1], floor))
        )

    @property
    def n_arms(self) -> int:
        return len(self.arms)

    @property
    def time(self) -> float:
        return self.tick / CONTROL_HZ

    @property
    def params(self):
        return self.task.params

    def reset(self, seed: int | None = None) -> dict:
        """Start a new episode (seeded when `seed` is given) and return the first observation."""
        if seed is not None:
            self.seed = seed
            self._rng = np.random.default_rng(seed)
            for est in self.estimators:
                est.rng = self._rng
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        params = self.task.sample(self._rng)
        self.task.params = params
        self.task.apply(m, d, params)
        start = self.task.start_pose(params)
        for a, arm in enumerate(self.arms):
            d.qpos[arm.qpos] = solve_ik(m, d, arm, start.pos[a], start.rot[a])
            d.qpos[arm.finger_qpos] = start.gripper[a] * panda.FINGER_TRAVEL
        mujoco.mj_forward(m, d)
        for ctrl in self.controllers:
            ctrl.reset(m, d)
        for _ in range(int(round(self.config.settle_s * CONTROL_HZ))):
            for a, ctrl in enumerate(self.controllers):
                ctrl.sense(m, d)
                ctrl.compute(d, start.pos[a], start.rot[a], start.gripper[a])
            mujoco.mj_step(m, d, nstep=self._substeps)
        for ctrl in self.controllers:
            ctrl.reset(m, d)
        for est in self.estimators:
            est.reset()
        self.task.reset_progress()
        self._true_wrench = np.zeros((self.n_arms, 6))
        self._safety_stop = False
        self.tick = 0
        self._tau = np.zeros((self.n_arms, panda.N_JOINTS))
        if self.cameras is not None:
            self.cameras.reset()
        return self._observe()

    def step(self, command: Command) -> dict:
        """Apply one command for one control tick (10 physics steps) and observe."""
        command.validate(self.n_arms)
        m, d = self.model, self.data
        for a, ctrl in enumerate(self.controllers):
            ctrl.compute(d, command.pos[a], command.rot[a], command.gripper[a])
        self._tau = _read(d.ctrl, self._motors)
        mujoco.mj_step(m, d, nstep=self._substeps)
        for ctrl in self.controllers:
            ctrl.sense(m, d)
        self.tick += 1
        if len(self.truths) == 1:
            self._true_wrench = self.truths[0](m, d)[None]
        else:
            self._true_wrench = np.stack([truth(m, d) for truth in self.truths])
        self.task.update(m, d, self._true_wrench)
        if max_force_norm(
            self._true_wrench
        ) > self.config.limits.reflex_force or self.task.safety_violation(m, d):
            self._safety_stop = True
            for ctrl in self.controllers:
                ctrl.halt()
        return self._observe()

    def _observe(self) -> dict:
        m, d = self.model, self.data
        ctrls = self.controllers
        if len(ctrls) == 1:
            c = ctrls[0]
            tcp_pos, tcp_rot = c.pos[None].copy(), c.rot[None].copy()
            wrench = self.estimators[0].estimate(d, c.jac)[None]
        else:
            tcp_pos, tcp_rot = np.stack([c.pos for c in ctrls]), np.stack([c.rot for c in ctrls])
            wrench = np.stack(
                [est.estimate(d, c.jac) for est, c in zip(self.estimators, ctrls, strict=True)]
            )
        if isinstance(self._finger_qpos, slice):  # one arm: the mean of its two fingers
            left, right = d.qpos[self._finger_qpos].tolist()
            gripper = np.array([(left + right) / 2 / panda.FINGER_TRAVEL])
        else:
            fingers = d.qpos[self._finger_qpos]
            gripper = (fingers[:, 0] + fingers[:, 1]) / 2 / panda.FINGER_TRAVEL
        obs = {
            "time": self.time,
            "tcp_pos": tcp_pos,
            "tcp_rot": tcp_rot,
            "gripper": gripper,  # the mean of the two fingers (np.mean's sum and division)
            "q": _read(d.qpos, self._qpos),
            "qd": _read(d.qvel, self._dof),
            "tau": self._tau if self.tick else np.zeros((self.n_arms, panda.N_JOINTS)),
            "wrench": wrench,
            "objects": self.task.objects(m, d),
        }
        if self.cameras is not None and self.cameras.due(self.tick):
            obs["images"] = self.cameras.render(d)
        return obs

    def success(self) -> bool:
        return self.task.success(self.model, self.data)

    def unstable(self) -> bool:
        """Whether MuJoCo hit a diverging state (it then resets the data itself)
        during this episode."""
        return bool(self._warnings[_BADQACC] > 0)

    def safety_stopped(self) -> bool:
        """Whether the safety reflex stopped the arm in this episode (a true contact force above
        reflex_force, or the task's own safety check, e.g. the two arms of the bimanual platform
        touching: Task.safety_violation)."""
        return self._safety_stop

    def failed(self) -> bool:
        """The episode is lost: the task says so, the safety reflex stopped the arm, or the
        physics diverged."""
        return self.unstable() or self._safety_stop or self.task.failed(self.model, self.data)

    def timed_out(self) -> bool:
        return self.time >= self.task.time_limit

    def true_contact_wrench(self) -> np.ndarray:
        """(A, 6) simulator ground-truth contact wrench on each end effector, base frame."""
        return self._true_wrench.copy()

    def safety_report(self) -> list[dict[str, int]]:
        return [ctrl.report.as_dict() for ctrl in self.controllers]

    def close(self) -> None:
        if self.cameras is not None:
            self.cameras.close()


def _camera_names(task: Task) -> tuple[str, ...]:
    return ("external", *(f"{arm.prefix}wrist" for arm in task.arms))


def task_cameras(task: str) -> tuple[str, ...]:
    """The cameras an env of `task` renders: the shared external camera, then each
    arm's wrist camera."""
    if task not in REGISTRY:
        raise ValueError(f"unknown task {task!r}; choose from {sorted(REGISTRY)}")
    return _camera_names(REGISTRY[task])


_COMPILED: dict[
    str, mujoco.MjModel
] = {}  # MJCF text -> its compiled model, never handed out (only copies)


def compile_model(mjcf: str) -> mujoco.MjModel:
    """The compiled model of an MJCF text: a copy (mj_copyModel, every field) of the model compiled
    the first time this process saw the text. Envs change their model per episode (Task.apply), so
    each gets its own copy."""
    model = _COMPILED.get(mjcf)
    if model is None:
        model = _COMPILED[mjcf] = mujoco.MjModel.from_xml_string(mjcf)
    return copy.copy(model)


def _arm_index(indices: list[np.ndarray]) -> slice | np.ndarray:
    """One arm's consecutive indices as a slice, else the (A, k) index array of all arms."""
    index = as_slice(indices[0]) if len(indices) == 1 else None
    return index if isinstance(index, slice) else np.stack(indices)


def _read(values: np.ndarray, index: slice | np.ndarray) -> np.ndarray:
    """(A, k) copy of a per-arm stream of a MuJoCo array (`_arm_index`)."""
    return values[index][None].copy() if isinstance(index, slice) else values[index]


def solve_ik(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    arm: ArmHandles,
    pos: np.ndarray,
    rot: np.ndarray,
    iterations: int = 200,
    tol: float = 1e-6,
) -> np.ndarray:
    """Joint positions (7,) placing the TCP at (pos, rot) in the arm base frame
    (damped least squares)."""
    target_pos = arm.base_pos + arm.base_rot @ pos
    target_rot = arm.base_rot @ rot
    q = np.array(panda.READY_Q, float)
    lo = model.jnt_range[[model.dof_jntid[i] for i in arm.dof], 0]
    hi = model.jnt_range[[model.dof_jntid[i] for i in arm.dof], 1]
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for _ in range(iterations):
        data.qpos[arm.qpos] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)  # the Jacobian needs the com-based motion dofs
        site = data.site(arm.site)
        err = np.concatenate(
            [target_pos - site.xpos, rotation_error(target_rot, site.xmat.reshape(3, 3))]
        )
        if np.linalg.norm(err) < tol:
            break
        mujoco.mj_jacSite(model, data, jacp, jacr, arm.site)
        jac = np.vstack([jacp[:, arm.dof], jacr[:, arm.dof]])
        dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), err)
        dq += 0.1 * (np.eye(7) - np.linalg.pinv(jac) @ jac) @ (np.array(panda.READY_Q) - q)
        q = np.clip(q + dq, lo, hi)
    return q


def make_env(
    task: str,
    *,
    variant: str = "default",
    seed: int = 0,
    cameras: bool = True,
    config: EnvConfig | None = None,
) -> Env:
    """The public constructor: `make_env("usb_insertion", seed=3).reset()`."""
    config = config or EnvConfig()
    if not cameras:
        config = EnvConfig(
            CameraConfig(enabled=False),
            config.gains,
            config.limits,
            config.wrench_noise,
            config.settle_s,
        )
    return Env(make_task(task, variant), seed=seed, config=config)
