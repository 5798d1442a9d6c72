"""Fakes for the real-time runtime's tests: a fast analytic policy (also served by teacher server
processes) and an in-process robot whose state ticks follow the host clock. Light imports: spawned
servers import this module."""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from fdl.conventions.layout import PER_ARM
from fdl.conventions.normalizer import Normalizer
from fdl.deploy import Executor, ExecutorConfig, Reference
from fdl.deploy.chunk_sampler import ChunkSampler
from fdl.deploy.inputs import WrenchHistory
from fdl.methods import METHODS
from fdl.models.prefix import Prefix
from fdl.runtime.robot import Frames, Proprio, Wrench

EYE6 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
START_POS = np.array([[0.45, 0.0, 0.25]])


class FakePolicy:
    """The Policy interface of fdl.deploy.policy with analytic networks.

    reference(): x of the chunk = 1 cm per second of its query time t_k, y = eps[:, 1] / 1000 (the
    seeded noise), and context tokens built from the images, the wrench history and the instruction,
    so a served reference shows whether every input arrived intact; `reference_s` of sleep first;
    `corrupt` "nan" or "state" serves a chunk of NaN or one relative to another state (what a
    hostile server could send). correct(): zero corrections, each query's (id, start time) recorded;
    `hang` maps a query id to a sleep (s), `fail_at` raises at that query id."""

    name, n_arms, horizon, action_dim, sampler = "full", 1, 20, PER_ARM, ChunkSampler()
    cameras, image_size = ("external",), 4  # what its queries carry: one 4 x 4 frame

    def __init__(self, reference_s=0.0, hang=None, fail_at=None, corrupt=None):
        self.normalizer = Normalizer(PER_ARM, PER_ARM, 6)
        self.normalizer.fitted.fill_(True)
        self.executor = Executor(
            ExecutorConfig(**METHODS["full"].executor, k_steps=5), self.normalizer, 1
        )
        self.reference_s, self.hang, self.fail_at, self.corrupt = (
            reference_s,
            hang or {},
            fail_at,
            corrupt,
        )
        self.queries: list[tuple[int, float]] = []
        self.reset()

    @property
    def uses_student(self):
        return self.executor.uses_student

    def reset(self, seed=None):
        self.executor.reset()
        self.queries = []
        self.input_max = {"student": None, "teacher": None}

    def history(self):
        return WrenchHistory(0.1, 100.0, 1)

    def place_teacher(self, device):
        """Analytic networks run where they are called: only the host's CPU is accepted."""
        if device != "cpu":
            raise ValueError(f"the fake policy has no networks to place on {device}")

    def reference(self, t, obs, instruction, history, eps):
        time.sleep(self.reference_s)
        chunk = torch.zeros(self.horizon, PER_ARM, dtype=torch.float64)
        chunk[:, 0] = 0.01 * t
        chunk[:, 1] = eps[0, :, 1].double() / 1000.0
        chunk[:, 3:9] = torch.tensor(EYE6, dtype=torch.float64)
        chunk[:, 9] = 0.5
        values, mask = history.raw(t)
        image = np.stack([np.asarray(v, np.float64) for _, v in sorted(obs["images"].items())])
        tokens = torch.tensor(
            [
                [
                    [image.mean(), image.std(), float(values.sum()), float(mask.sum())],
                    [float(len(instruction)), float(obs["gripper"][0]), 0.0, 0.0],
                ]
            ],
            dtype=torch.float32,
        )
        pos, rot = (
            torch.from_numpy(np.asarray(obs[k], np.float64)) for k in ("tcp_pos", "tcp_rot")
        )
        if self.corrupt == "nan":
            chunk[:, 2] = math.nan
        elif self.corrupt == "state":
            # 2 m below: the chunk would be executed from a state the robot is not in
            pos = pos - 2.0
        return Reference(
            chunk, pos, rot, float(t), Prefix(tokens, torch.ones(1, 2, dtype=torch.bool))
        )

    def correct(self, query, obs, history):
        self.queries.append((query.id, query.start_time))
        if query.id == self.fail_at:
            raise RuntimeError(f"student query {query.id} failed")
        time.sleep(self.hang.get(query.id, 0.0))
        return torch.zeros(1, 5, 9), torch.zeros(1, 5, 9)


class FakeRobot:
    """The Robot protocol (and what fdl.runtime.run.run_realtime reads besides) without physics:
    state n is stamped epoch + n P once the clock has reached it (before, the state of its
    creation), frames on the 30 Hz camera ticks, a wrench that changes every tick; sent commands and
    stop calls are recorded with their host times. `interrupt_at` raises KeyboardInterrupt (as
    Ctrl-C would) when the loop reads the state of that tick; `slow_from` = (tick, seconds): from
    that tick on every read of the pose takes that long (a slow driver)."""

    n_arms, instruction = 1, "insert the usb plug into the port"

    def __init__(self, period=0.01, interrupt_at=None, slow_from=None):
        self.period, self.interrupt_at, self.slow_from = period, interrupt_at, slow_from
        self.created, self.epoch, self.sent, self.stops, self.closed = (
            time.perf_counter(),
            None,
            [],
            [],
            False,
        )

    def wait_ready(self, timeout_s):
        pass

    def start(self, epoch):
        self.epoch = epoch

    def _reading(self) -> tuple[float, int]:
        """(stamp, tick) of the latest state."""
        n = (
            -1
            if self.epoch is None
            else math.floor((time.perf_counter() - self.epoch) / self.period + 1e-9)
        )
        return (self.created, 0) if n < 0 else (self.epoch + n * self.period, n)

    def proprio(self):
        stamp, n = self._reading()
        if self.interrupt_at is not None and n >= self.interrupt_at:
            raise KeyboardInterrupt
        if self.slow_from is not None and n >= self.slow_from[0]:
            time.sleep(self.slow_from[1])
        return Proprio(stamp, START_POS.copy(), np.eye(3)[None], np.array([0.5]))

    def wrench(self):
        stamp, n = self._reading()
        return Wrench(stamp, np.full((1, 6), 0.1 * (n % 7)))

    def frames(self):
        stamp, n = self._reading()
        # the latest camera frame k (due at tick ceil(k * 100 / 30)) at tick n
        frame = math.floor(n * 30 / 100)
        frame_stamp = stamp + (math.ceil(frame * 100 / 30 - 1e-9) - n) * self.period
        return Frames(frame_stamp, {"external": np.full((4, 4, 3), frame % 251, np.uint8)})

    def send(self, command):
        command.validate(1)
        self.sent.append((time.perf_counter(), command))

    def stop(self):
        self.stops.append(time.perf_counter())

    def fault(self):
        return None

    def true_contact_wrench(self):
        return None

    def outcome(self):
        return {"ended": False, "success": False}

    def status(self):
        return {"late_ticks": 0, "held_ticks": 0, "stopped": bool(self.stops), "fault": None}

    def episode_ended(self):
        return False

    def close(self):
        self.closed = True
