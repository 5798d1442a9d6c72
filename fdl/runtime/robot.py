"""What the runtime needs of a robot, and nothing more (the simulator implements it; a
robot driver would).

    robot.start(epoch)
        # state ticks at epoch + n / control_hz (host clock); a real robot streams anyway
    robot.proprio() -> Proprio | None
        # the latest TCP pose per arm (its base frame) and gripper opening
    robot.wrench() -> Wrench | None
        # the latest estimated external wrench per arm (base frame, N and N*m)
    robot.frames() -> Frames | None     # the latest camera frames {camera: (H, W, 3) uint8}
    robot.send(command)      # a sim.Command: absolute TCP pose targets and gripper openings per arm
    robot.stop()          # hold still and ignore every later command (safe to call from any thread)
    robot.fault() -> str | None
        # why the robot stopped by itself (reflex, lost connection), else None
    robot.close()

Every reading carries its timestamp: seconds on the host's monotonic clock (time.perf_counter,
system-wide on Linux), the time the reading describes. The runtime's episode time is that clock
minus the epoch it started the robot with; a driver whose robot keeps its own clock maps it onto the
host clock once at connection. Commands follow sim.Command: rotations are rotation matrices,
grippers in [0, 1]; the robot's own controller enforces its workspace, speed and force limits. None
means no reading has arrived yet.

A Franka Panda (docs/realtime.md, "The robot interface") implements it with a Cartesian impedance
controller (franka_ros' cartesian_impedance_example_controller, or libfranka's torque interface
running the same law) whose equilibrium pose is the command; O_T_EE for the TCP pose, O_F_ext_hat_K
for the external wrench estimate (from joint torques, in the base frame, as the simulator estimates
it) and the gripper width from franka_gripper; camera frames from the camera driver with their
capture stamps; stop() switches to holding the measured pose (or franka::Robot::stop).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from sim import Command


@dataclass(frozen=True)
class Proprio:
    time: float  # host clock, s
    tcp_pos: np.ndarray  # (A, 3) m
    tcp_rot: np.ndarray  # (A, 3, 3)
    gripper: np.ndarray  # (A,) opening in [0, 1]


@dataclass(frozen=True)
class Wrench:
    time: float
    wrench: np.ndarray  # (A, 6) [f; tau], N and N*m, base frame


@dataclass(frozen=True)
class Frames:
    time: float
    images: Mapping[str, np.ndarray]  # {camera: (H, W, 3) uint8}


class Robot(Protocol):
    """The robot behind the runtime (see the module doc)."""

    n_arms: int

    def start(self, epoch: float) -> None: ...

    def proprio(self) -> Proprio | None: ...

    def wrench(self) -> Wrench | None: ...

    def frames(self) -> Frames | None: ...

    def send(self, command: Command) -> None: ...

    def stop(self) -> None: ...

    def fault(self) -> str | None: ...

    def close(self) -> None: ...
