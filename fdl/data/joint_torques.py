"""External joint torques from the TCP wrench: tau_ext = J(q)^T w per arm, batched
through pytorch-kinematics.

    tau = external_joint_torques(q (..., A, 7), wrench (..., A, 6)) -> (..., A, 7) float64, N*m
    times, tau = joint_torque_stream(episode)   # at its wrench timestamps: (Nc,), (Nc, A, 7)
    w = tcp_wrenches(urdf_chain(path, "tcp"), q (..., A, n), tau (..., A, n))   # back: (..., A, 6)

The signal a Franka reports beside its wrench is tau_ext_hat_filtered (libfranka RobotState: the
estimated external torque on each of the 7 joints, filtered); its O_F_ext_hat_K wrench is derived
from those torques. TA-VLA (arXiv 2509.07962) conditions on the joint torques, so that is what the
method's input is here. The recordings hold the base-frame TCP wrench estimate w = [f; tau] and the
joint positions q of every control tick (sim.dataset: wrench/estimated, proprio/q); the external
joint torques that wrench stands for are J(q)^T w, with J the 6x7 TCP Jacobian [linear; angular] in
the arm's base frame from the Panda URDF (sim.panda, the same numbers as the simulated arm; its FK
and Jacobian match MuJoCo's, tests/test_kinematics.py). Every arm is in its own base frame, so one
chain serves any number of arms.

The conversion runs when an episode's training windows are built (fdl.data.windows, once per episode
and run: 60 episodes of usb_insertion take about a second) and, at deployment, on the held samples
of the live history (fdl.deploy.inputs.JointTorqueHistory), the same function on the same (q, w)
samples: the recorded datasets stay as collected. A real arm measures the joint torques and derives
the wrench; here the wrench is what was recorded, so J^T w holds the part of the contact torques the
TCP wrench expresses (the estimate's damped least squares projects them onto the row space of J):
torques of a contact on a link, which no TCP wrench describes, are absent. In these tasks contact is
at the hand and its tool. The way back, for a recording that holds joint torques rather than a
wrench (fdl import lerobot), is the estimator's own damped least squares w = (J J^T + lambda^2 I)^-1
J tau (sim.wrench, lambda = 1e-3) on the chain of the robot's own URDF.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytorch_kinematics as pk
import torch

from fdl.conventions.timing import hold_index
from sim import panda

TCP_FRAME = "tcp"  # the URDF's end link: the TCP the wrench is expressed at


@functools.lru_cache(maxsize=1)
def panda_chain() -> pk.SerialChain:
    """The Panda chain base -> tcp from sim.panda's URDF, float64 on the CPU (built
    once per process)."""
    return pk.build_serial_chain_from_urdf(panda.panda_urdf().encode(), TCP_FRAME).to(
        dtype=torch.float64
    )


def external_joint_torques(q: np.ndarray, wrench: np.ndarray) -> np.ndarray:
    """J(q)^T w for every arm and sample: q (..., A, 7) rad, wrench (..., A, 6) [f; tau] (N, N*m) in
    the arm's base frame at its TCP -> (..., A, 7) N*m, float64; one batched Jacobian
    call for all of them."""
    q, wrench = np.asarray(q, np.float64), np.asarray(wrench, np.float64)
    if q.shape[-1] != panda.N_JOINTS or wrench.shape[-1] != 6 or q.shape[:-1] != wrench.shape[:-1]:
        raise ValueError(
            f"joint positions (..., A, {panda.N_JOINTS}) and wrenches (..., A, 6) must agree, got "
            f"{q.shape} and {wrench.shape}"
        )
    lead = q.shape[:-1]
    if not q.size:
        return np.zeros((*lead, panda.N_JOINTS))
    jac = panda_chain().jacobian(torch.from_numpy(q.reshape(-1, panda.N_JOINTS)))  # (M, 6, 7)
    tau = (jac.transpose(1, 2) @ torch.from_numpy(wrench.reshape(-1, 6))[..., None])[..., 0]
    return tau.numpy().reshape(*lead, panda.N_JOINTS)


def joint_torque_stream(episode) -> tuple[np.ndarray, np.ndarray]:
    """An episode's external joint torques at its wrench timestamps: times (Nc,), torques (Nc, A,
    7), each sample from the wrench estimate and the joint positions of the same control tick (the
    latest q at or before it)."""
    wrench_time = np.asarray(episode["wrench/time"], np.float64)
    idx, _ = hold_index(np.asarray(episode["proprio/time"], np.float64), wrench_time)
    return wrench_time, external_joint_torques(
        episode["proprio/q"][idx], episode["wrench/estimated"]
    )


# lambda of the damped pseudo-inverse, the simulator's estimator's (sim.wrench)
WRENCH_DAMPING = 1e-3


def urdf_chain(urdf: str | Path, end_link: str) -> pk.SerialChain:
    """The serial chain base -> `end_link` of a URDF file, float64 on the CPU."""
    path = Path(urdf)
    if not path.is_file():
        raise FileNotFoundError(f"URDF {path} does not exist; pass the robot's URDF file (--urdf)")
    try:
        chain = pk.build_serial_chain_from_urdf(path.read_bytes(), end_link)
    except (KeyError, ValueError) as err:
        raise ValueError(
            f"{path} has no chain to a link {end_link!r} ({err}); name the end-effector link the "
            "wrench is expressed at (--end-link)"
        ) from None
    return chain.to(dtype=torch.float64)


def tcp_wrenches(chain: pk.SerialChain, q: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """The end-effector wrench [f; tau] (N, N*m, base frame) that external joint torques stand for:
    q, tau (..., A, n) rad and N*m -> (..., A, 6) float64, w = (J J^T + lambda^2 I)^-1 J tau per
    sample and arm, one batched Jacobian call; n is the chain's joint count."""
    q, tau = np.asarray(q, np.float64), np.asarray(tau, np.float64)
    n = len(chain.get_joint_parameter_names())
    if q.shape != tau.shape or q.shape[-1] != n:
        raise ValueError(
            f"joint positions and torques must both be (..., A, {n}) for this chain, got {q.shape} "
            f"and {tau.shape}"
        )
    jac = chain.jacobian(torch.from_numpy(q.reshape(-1, n)))  # (M, 6, n)
    gram = jac @ jac.transpose(1, 2) + WRENCH_DAMPING**2 * torch.eye(6, dtype=torch.float64)
    rhs = jac @ torch.from_numpy(tau.reshape(-1, n))[..., None]
    return torch.linalg.solve(gram, rhs)[..., 0].numpy().reshape(*q.shape[:-1], 6)
