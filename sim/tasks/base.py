"""The task interface: fixtures, a randomized initial state, hidden physics, success and metrics.

A task is instantiated once per environment. `sample` draws one episode's parameters from a
seeded generator: `visible` values are what cameras (and a human teleoperator) can resolve,
`hidden` values only contact reveals. `apply` writes them into the compiled model (MuJoCo
model fields are mutable, so one compiled model serves every episode of a variant).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim.controller import SafetyLimits
from sim.geometry import max_force_norm
from sim.scene import ArmMount, TaskFragment

# The floor lies this far below a task's lowest working contact. A command at the floor presses that
# surface with at most K * FLOOR_MARGIN = 24 N (K = 800 N/m), under every task's damage limit
# (25-40 N), and still leaves the 3 cm the deepest expert press (button_pressing's MAX_PRESS) needs.
FLOOR_MARGIN = 0.03  # m
FINGERTIP = 0.004  # the fingertips' bottoms below the TCP (sim/panda.py's finger boxes), m


@dataclass
class EpisodeParams:
    visible: dict[str, float] = field(default_factory=dict)
    hidden: dict[str, float] = field(default_factory=dict)

    def flat(self) -> dict[str, float]:
        """All parameters as one flat dict, hidden ones prefixed `hidden.`, for
        dataset attributes."""
        return {
            **{f"visible.{k}": v for k, v in self.visible.items()},
            **{f"hidden.{k}": v for k, v in self.hidden.items()},
        }


@dataclass(frozen=True)
class StartPose:
    """Initial TCP pose per arm (arm base frame) and gripper opening in [0, 1]."""

    pos: np.ndarray  # (A, 3)
    rot: np.ndarray  # (A, 3, 3)
    gripper: np.ndarray  # (A,)


class Task(ABC):
    name: str
    instruction: str
    time_limit: float  # s
    variants: tuple[str, ...] = ("default",)
    arms: tuple[ArmMount, ...] = (ArmMount(),)
    # A true contact force this high damages the object or the tool: the episode is lost (success by
    # forcing is failure). Every task sets a finite value grounded in what the real parts tolerate
    # (docs/simulator.md's task table).
    damage_limit_n: float

    def __init__(self, variant: str = "default"):
        if variant not in self.variants:
            raise ValueError(
                f"task {self.name!r} has no variant {variant!r}; choose one of {self.variants}"
            )
        self.variant = variant
        self.params = EpisodeParams()
        self.peak_force = 0.0

    @abstractmethod
    def fragment(self) -> TaskFragment:
        """MJCF of the fixtures and tools of this variant."""

    def bind(self, model: mujoco.MjModel) -> None:  # noqa: B027 - optional hook
        """Look up ids once after compilation."""

    @abstractmethod
    def sample(self, rng: np.random.Generator) -> EpisodeParams:
        """Draw one episode's visible and hidden parameters."""

    @abstractmethod
    def apply(self, model: mujoco.MjModel, data: mujoco.MjData, params: EpisodeParams) -> None:
        """Write the episode parameters into model/data (before the first mj_forward)."""

    @abstractmethod
    def start_pose(self, params: EpisodeParams) -> StartPose:
        """Initial TCP pose of each arm."""

    @abstractmethod
    def objects(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """Coarse object poses {name: (7,) xyz + wxyz quat} as a camera or a
        person would see them."""

    @abstractmethod
    def lowest_contact(self) -> float:
        """World height of the TCP at the lowest contact the task needs (the hand
        pointing down), m."""

    @property
    def floor_z(self) -> float:
        """The lowest world height the TCP may be commanded to: FLOOR_MARGIN below
        `lowest_contact`."""
        return self.lowest_contact() - FLOOR_MARGIN

    def reset_progress(self) -> None:
        """Clear per-episode progress; tasks with more history extend it (calling super)."""
        self.peak_force = 0.0

    def update(
        self, model: mujoco.MjModel, data: mujoco.MjData, contact_wrench: np.ndarray
    ) -> None:
        """Called after every control tick with the true contact wrench (A, 6);
        tracks the peak force."""
        self.peak_force = max(self.peak_force, max_force_norm(contact_wrench))

    def damaged(self) -> bool:
        return self.peak_force >= self.damage_limit_n

    @abstractmethod
    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """Whether the task is accomplished in the current state (and history)."""

    def arm_limits(self, prefix: str, limits: SafetyLimits) -> SafetyLimits:
        """The safety limits of the arm `prefix` (its floor already set): a bimanual task
        narrows each arm's box."""
        return limits

    def safety_violation(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """Checked every control tick: True stops the arms and ends the episode as a safety stop
        (e.g. the arms touching each other on the bimanual platform). Single-arm tasks have none."""
        return False

    def failed(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """Whether the episode is irrecoverably lost (ends it early); default: the
        object was damaged."""
        return self.damaged()
