"""Scripted experts: the teleoperator of the suite.

An expert sees what a person would see (coarse object poses from `obs["objects"]`, its own
proprioception) and feels the estimated wrench `obs["wrench"]`. A `blind` expert runs the same
script with the wrench replaced by zeros, which measures how much force matters in a task.
Human-like variability (speed, pauses, small pose noise) is drawn per episode from the seed.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from sim.env import CONTROL_HZ, Command
from sim.geometry import norm

DT = 1.0 / CONTROL_HZ


@dataclass(frozen=True)
class HumanStyle:
    """Per-episode operator variability."""

    speed: float  # multiplies every nominal speed
    pause: float  # s, hesitation before each contact phase
    pose_noise: np.ndarray  # (3,) m, offset of the operator's aim from the perceived pose

    @classmethod
    def sample(cls, rng: np.random.Generator, pose_noise_std: float = 0.0003) -> HumanStyle:
        return cls(
            speed=float(rng.uniform(0.8, 1.2)),
            pause=float(rng.uniform(0.0, 0.3)),
            pose_noise=rng.normal(0.0, pose_noise_std, 3),
        )


def move_toward(current: np.ndarray, goal: np.ndarray, speed: float) -> tuple[np.ndarray, bool]:
    """One tick of straight-line motion at `speed` m/s; returns (next point, arrived)."""
    delta = goal - current
    dist = norm(delta)
    step = speed * DT
    if dist <= step:
        return goal.copy(), True
    return current + delta * (step / dist), False


class Expert(ABC):
    """`reset(obs)` at the start of an episode, then `act(obs) -> Command` every control tick."""

    def __init__(self, blind: bool = False, seed: int = 0):
        self.blind = blind
        self.rng = np.random.default_rng(seed)
        self.style = HumanStyle.sample(self.rng)
        self.phase = "start"
        self.phase_time = 0.0

    def reset(self, obs: dict) -> None:
        self.style = HumanStyle.sample(self.rng)
        self.phase, self.phase_time = "start", 0.0
        self.start(obs)

    def act(self, obs: dict) -> Command:
        wrench = np.zeros_like(obs["wrench"]) if self.blind else np.asarray(obs["wrench"])
        self.phase_time += DT
        return self.policy(obs, wrench)

    def goto(self, phase: str) -> None:
        self.phase, self.phase_time = phase, 0.0

    def approach(self, hover: np.ndarray, speed: float = 0.12) -> None:
        """The common opening (phases start -> pause -> descend): move to `hover`, then
        hesitate style.pause."""
        if self.phase == "start":
            self.target, arrived = move_toward(self.target, hover, speed * self.style.speed)
            if arrived:
                self.goto("pause")
        elif self.phase_time >= self.style.pause:
            self.goto("descend")

    @abstractmethod
    def start(self, obs: dict) -> None:
        """Plan from the first observation."""

    @abstractmethod
    def policy(self, obs: dict, wrench: np.ndarray) -> Command:
        """The command for this tick given the observation and the (possibly
        blinded) wrench (A, 6)."""
