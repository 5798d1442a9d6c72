"""External wrench at the TCP: estimated from joint torques like on a real Panda, and the truth.

Estimate: tau_ext = (contact rows of the constraint Jacobian)^T (contact constraint forces),
restricted to the arm's joints (joint limits and equality rows excluded), then
w = (J J^T + lambda^2 I)^-1 J tau_ext, expressed in the arm base frame, plus bias and noise.
Truth: mj_contactForce summed over every contact that touches the hand, fingers or held tool,
as the force/torque acting on the end effector about the TCP.
Reported contact force: the estimate low-pass filtered like a real robot's (ContactForceLowPass),
the definition of the peak contact force of the paper; the truth keeps every impact
transient of the solver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.signal import butter

from sim import linalg
from sim.controller import ArmHandles, as_slice, hand_bodies

# The contact constraint types, by name: their values and their place in mjtConstraint change
# between MuJoCo releases (4.2 added mjCNSTR_FRICTION_CAPSTAN after them).
CONTACT_CONSTRAINTS = tuple(
    int(mujoco.mjtConstraint.__members__[name])
    for name in (
        "mjCNSTR_CONTACT_FRICTIONLESS",
        "mjCNSTR_CONTACT_PYRAMIDAL",
        "mjCNSTR_CONTACT_ELLIPTIC",
    )
)
_IS_CONTACT = np.isin(
    np.arange(max(int(c) for c in mujoco.mjtConstraint.__members__.values()) + 1),
    CONTACT_CONSTRAINTS,
)  # indexed by constraint type: a look-up, cheaper than isin every tick


def contact_rows(data: mujoco.MjData) -> np.ndarray:
    """(nefc,) bool: which constraint rows are contacts (any cone), by constraint type."""
    return _IS_CONTACT[data.efc_type[: data.nefc]]


@dataclass(frozen=True)
class WrenchNoise:
    force_std: float = 0.2  # N, white noise per sample
    torque_std: float = 0.01  # N*m
    force_bias: float = 0.0  # N, magnitude bound of a constant per-episode bias per axis
    torque_bias: float = 0.0  # N*m
    damping: float = 1e-3  # lambda of the damped pseudo-inverse


class WrenchEstimator:
    """Torque-based estimate of the external TCP wrench (6,) [f; tau] in the arm base frame."""

    def __init__(self, arm: ArmHandles, noise: WrenchNoise, rng: np.random.Generator):
        self.arm, self.noise, self.rng = arm, noise, rng
        n = noise
        self._std = np.array([n.force_std] * 3 + [n.torque_std] * 3)
        self._damping = n.damping**2 * np.eye(6)
        self._zero = np.zeros(len(arm.dof))
        self._zero6 = np.zeros(6)
        self._world_frame = arm.world_frame
        self._dof = as_slice(arm.dof)
        self.bias = np.zeros(6)

    def reset(self) -> None:
        n = self.noise
        bound = np.array([n.force_bias] * 3 + [n.torque_bias] * 3)
        self.bias = self.rng.uniform(-1.0, 1.0, 6) * bound

    def external_joint_torques(self, data: mujoco.MjData) -> np.ndarray:
        """(7,) generalized force of all contacts on the arm's joints."""
        rows = self._contact_rows(data)
        if rows is None:
            return self._zero.copy()
        efc_j = data.efc_J.reshape(data.nefc, -1)
        # (7, n) in C order, the layout of numpy's efc_j[rows][:, index].T (the layouts
        # decide BLAS's rounding)
        return efc_j[rows, self._dof].T.copy() @ data.efc_force[rows].copy()

    @staticmethod
    def _contact_rows(data: mujoco.MjData) -> slice | np.ndarray | None:
        """The contact rows of the constraint arrays, None without any. MuJoCo groups the rows by
        type, contacts after the equality, friction and limit rows: when the rows from there to the
        end start and end with a contact type, they are that block (a slice); any other arrangement
        (rows of another type after the contacts) gives the index array of the rows whose type is a
        contact type (contact_rows)."""
        first, nefc = data.ne + data.nf + data.nl, data.nefc
        if first == nefc:
            return None
        types = data.efc_type
        if _IS_CONTACT[types[first]] and _IS_CONTACT[types[nefc - 1]]:
            return slice(first, nefc)
        index = np.flatnonzero(contact_rows(data))
        return index if len(index) else None

    def estimate(self, data: mujoco.MjData, jac: np.ndarray) -> np.ndarray:
        """(6,) wrench estimate from the current constraint forces and the TCP Jacobian jac
        (6, 7), world frame."""
        if self._contact_rows(data) is None:
            # No contact: tau_ext = 0 and the damped solve gives exactly 0 (a signed zero), so the
            # estimate is 0 + bias + noise, with the same draws and the same additions.
            return (self._zero6 + self.bias) + self.rng.normal(0.0, 1.0, 6) * self._std
        tau_ext = self.external_joint_torques(data)
        wrench = linalg.solve(jac @ jac.T + self._damping, jac @ tau_ext)
        return self._to_base(wrench) + self.bias + self.rng.normal(0.0, 1.0, 6) * self._std

    def _to_base(self, wrench: np.ndarray) -> np.ndarray:
        if self._world_frame:
            return wrench + 0.0  # r^T w, to the bit (ArmHandles.world_frame)
        r = self.arm.base_rot
        out = np.empty(6)
        out[:3], out[3:] = r.T @ wrench[:3], r.T @ wrench[3:]
        return out


class ContactWrenchTruth:
    """Ground-truth contact wrench on one arm's end effector, from mj_contactForce."""

    def __init__(self, model: mujoco.MjModel, arm: ArmHandles):
        self.arm = arm
        self._is_hand = np.zeros(model.nbody, bool)
        self._is_hand[hand_bodies(model, arm.prefix)] = True
        self._hand_geoms = frozenset(np.flatnonzero(self._is_hand[model.geom_bodyid]).tolist())
        self._world_frame = arm.world_frame

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        if data.ncon == 0:
            return np.zeros(6)
        contacts, hand = data.contact, self._hand_geoms
        touching, flips = [], []  # contacts between the hand (or its tool) and anything else
        for i, (geom1, geom2) in enumerate(
            zip(contacts.geom1.tolist(), contacts.geom2.tolist(), strict=True)
        ):
            on1 = geom1 in hand
            if on1 != (geom2 in hand):
                touching.append(i)
                flips.append(on1)  # the hand is geom1: the force on it is the opposite
        n = len(touching)
        if n == 0:
            return np.zeros(6)
        local = np.empty((n, 6))  # contact frame [normal, tangent, tangent; torques]
        for row, i in enumerate(touching):
            mujoco.mj_contactForce(model, data, i, local[row])
        frames = contacts.frame[touching].reshape(n, 3, 3)
        # frame^T f per contact: the world-frame force exerted by geom1 on geom2
        # (matmul's per-matrix product)
        forces = (frames.transpose(0, 2, 1) @ local[:, :3, None]).reshape(n, 3).tolist()
        cx, cy, cz = data.site_xpos[self.arm.site].tolist()
        f0 = f1 = f2 = t0 = t1 = t2 = 0.0
        for (x, y, z), (px, py, pz), flip in zip(
            forces, contacts.pos[touching].tolist(), flips, strict=True
        ):
            if flip:
                x, y, z = -x, -y, -z
            lx, ly, lz = px - cx, py - cy, pz - cz  # lever from the TCP
            f0, f1, f2 = f0 + x, f1 + y, f2 + z
            t0, t1, t2 = t0 + (ly * z - lz * y), t1 + (lz * x - lx * z), t2 + (lx * y - ly * x)
        total = np.array([f0, f1, f2, t0, t1, t2])
        if self._world_frame:
            return total + 0.0  # r^T total, to the bit (ArmHandles.world_frame)
        r = self.arm.base_rot
        out = np.empty(6)
        out[:3], out[3:] = r.T @ total[:3], r.T @ total[3:]
        return out


class ContactForceLowPass:
    """Causal 2nd-order Butterworth low-pass of the estimated contact force, per arm
    and force component.

        lp = ContactForceLowPass(n_arms=A)            # 10 Hz cut-off at the 100 Hz control rate
        norm (A,) = lp.update(obs["wrench"] (A, 6))   # every control tick: filtered |f| per arm, N

    A real Panda's external wrench (estimated from joint torques) is noisy and every force-control
    pipeline low-pass filters it before using or reporting it. The cut-off is 10 Hz: contact forces
    the impedance controller can follow (K = 800 N/m, a TCP speed limit of 0.25 m/s) change on time
    scales of tens of ms and more, while a rigid 1 kHz solver's impact transients and the 0.2 N
    estimate noise last about one 10 ms tick, energy near the 50 Hz Nyquist rate where the
    (bilinear) filter has its zeros: a one-tick spike keeps 28 % of its height, a step passes fully
    after ~0.1 s. 10 Hz is a common cut-off for force/torque signals in force-control loops
    (libfranka's first-order filter default of 100 Hz is meant for command signals at its 1 kHz loop
    and would lie above Nyquist here). Unit DC gain, maximally flat pass band, starts at rest (zero
    force); torques are not filtered.
    """

    def __init__(self, n_arms: int, rate_hz: float = 100.0, cutoff_hz: float = 10.0):
        if not 0.0 < cutoff_hz < rate_hz / 2.0:
            raise ValueError(
                f"the cut-off must lie in (0, {rate_hz / 2.0}) Hz (Nyquist), got {cutoff_hz}"
            )
        self.n_arms = int(n_arms)
        self.b, self.a = butter(2, cutoff_hz, fs=rate_hz)
        self._coefficients = (*self.b.tolist(), *self.a.tolist()[1:])  # b0, b1, b2, a1, a2
        self.reset()

    def reset(self) -> None:
        # direct form II transposed state per arm and component
        self._z = np.zeros((2, self.n_arms, 3))

    def update(self, wrench) -> np.ndarray:
        """Filter one sample (A, 6) [f; tau] in N and N*m; returns the filtered force
        norm per arm (A,), N."""
        x = np.asarray(wrench, np.float64)
        if x.shape != (self.n_arms, 6):
            raise ValueError(f"a wrench sample must be ({self.n_arms}, 6), got {x.shape}")
        if self.n_arms == 1:
            return self._update_one(x)
        x, (b, a), z = x[:, :3], (self.b, self.a), self._z
        y = b[0] * x + z[0]
        z[0] = b[1] * x - a[1] * y + z[1]
        z[1] = b[2] * x - a[2] * y
        return np.sqrt(np.add.reduce(y * y, axis=-1))  # np.linalg.norm(y, axis=-1), the same floats

    def _update_one(self, x: np.ndarray) -> np.ndarray:
        """`update` for one arm: the same operations in the same order, on Python floats."""
        b0, b1, b2, a1, a2 = self._coefficients
        z = self._z
        (p0, p1, p2), (q0, q1, q2) = z[0, 0].tolist(), z[1, 0].tolist()
        x0, x1, x2 = x[0, :3].tolist()
        y0, y1, y2 = b0 * x0 + p0, b0 * x1 + p1, b0 * x2 + p2
        z[0, 0] = (b1 * x0 - a1 * y0 + q0, b1 * x1 - a1 * y1 + q1, b1 * x2 - a1 * y2 + q2)
        z[1, 0] = (b2 * x0 - a2 * y0, b2 * x1 - a2 * y1, b2 * x2 - a2 * y2)
        return np.array([math.sqrt((y0 * y0 + y1 * y1) + y2 * y2)])
