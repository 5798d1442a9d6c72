"""The bimanual platform: two Pandas side by side on one table, both facing the work area (+x).

Arm `a0_` stands at y = -ARM_Y, arm `a1_` at y = +ARM_Y; each has its own impedance controller,
safety limits, floor, joint-torque wrench estimate and wrist camera, and the scene keeps the one
external camera. Every pose, command and wrench carries the leading arm axis (a0_ first), each in
its arm's base frame (yaw 0: the base frames are the world frame shifted by the base position).

The arms never collide with each other, in two layers:
  1. Workspace separation: arm a0_'s TCP is confined to world y <= SEPARATION_Y - SEPARATION_MARGIN
     and arm a1_'s to y >= SEPARATION_Y + SEPARATION_MARGIN (each controller clamps its commands to
     that half, counted in its safety report), so the two hands work on their own sides of a plane.
  2. Contact check: the second arm's geoms carry collision bits that collide with the first arm's
     (and the world), never with its own (sim.panda.SECOND_ARM_CONTYPE), so arms that do meet
     (elbows, links, a tool on the other hand) produce contacts. Any contact between a body of one
     arm and a body of the other, except between the tools a task means to touch (`working_tools`,
     e.g. plug and socket), is a safety violation: both arms halt and the episode ends as a safety
     stop (Env.safety_stopped).
"""

from __future__ import annotations

from dataclasses import replace

import mujoco
import numpy as np

from sim import panda
from sim.controller import SafetyLimits
from sim.scene import ArmMount
from sim.tasks.base import Task

ARM_Y = 0.3  # m, each base's distance from the table's centre line
SEPARATION_Y = 0.0  # world y of the plane between the two arms' workspaces
# m, each TCP stays this far on its own side (a 6 cm corridor between the hands)
SEPARATION_MARGIN = 0.03
ARMS = (
    ArmMount("a0_", (0.0, -ARM_Y, 0.0)),
    ArmMount(
        "a1_",
        (0.0, ARM_Y, 0.0),
        contype=panda.SECOND_ARM_CONTYPE,
        conaffinity=panda.SECOND_ARM_CONAFFINITY,
    ),
)


def subtree(model: mujoco.MjModel, root: int) -> np.ndarray:
    """Ids of body `root` and all its descendants."""
    inside = np.zeros(model.nbody, bool)
    inside[root] = True
    for body in range(
        root + 1, model.nbody
    ):  # MuJoCo orders bodies depth first: parents before children
        inside[body] = inside[model.body_parentid[body]]
    return np.flatnonzero(inside)


class BimanualTask(Task):
    """A task for both arms of the platform. Subclasses call `super().bind(model)` and may
    name `working_tools`."""

    arms = ARMS
    working_tools: tuple[
        str, ...
    ] = ()  # geom names of tools (on different arms) meant to touch each other

    def bind(self, model: mujoco.MjModel) -> None:
        arm_of_body = np.full(model.nbody, -1)
        for index, mount in enumerate(self.arms):
            arm_of_body[subtree(model, model.body(f"{mount.prefix}base").id)] = index
        self._arm_of_geom = arm_of_body[model.geom_bodyid]
        self._working = np.zeros(model.ngeom, bool)
        for name in self.working_tools:
            self._working[model.geom(name).id] = True
        self.arm_collision = False

    def reset_progress(self) -> None:
        super().reset_progress()
        self.arm_collision = False

    def arm_limits(self, prefix: str, limits: SafetyLimits) -> SafetyLimits:
        """The arm's half of the table (see the module docstring), in its base frame."""
        index = [m.prefix for m in self.arms].index(prefix)
        base_y = self.arms[index].pos[1]
        low, high = list(limits.workspace_low), list(limits.workspace_high)
        if index == 0:
            high[1] = min(high[1], SEPARATION_Y - SEPARATION_MARGIN - base_y)
        else:
            low[1] = max(low[1], SEPARATION_Y + SEPARATION_MARGIN - base_y)
        return replace(limits, workspace_low=tuple(low), workspace_high=tuple(high))

    def safety_violation(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """Any contact between the two arms other than between their working tools."""
        if data.ncon == 0:
            return False
        geoms = data.contact.geom[: data.ncon]
        arms = self._arm_of_geom[geoms]
        between = (arms[:, 0] >= 0) & (arms[:, 1] >= 0) & (arms[:, 0] != arms[:, 1])
        between &= ~(self._working[geoms[:, 0]] & self._working[geoms[:, 1]])
        if between.any():
            self.arm_collision = True
        return bool(between.any())

    @staticmethod
    def to_base(mount: ArmMount, world: np.ndarray) -> np.ndarray:
        """A world point in the base frame of `mount` (the platform's bases have yaw 0)."""
        return np.asarray(world, float) - np.asarray(mount.pos, float)
