"""The simulator as the robot (fdl.runtime.robot): a sim env run in real time in its own process.

    robot = SimulatedRobot(SimulatedCell(task, variant, seed, image_size, approach_guard, agent,
                                         phase, deadline))
    robot.wait_ready(timeout_s)    # the env built and reset (seed: the evaluation's initial state);
                                   # its state readable from then on, stamped with the time
    robot.start(epoch); robot.proprio(); robot.send(command); ...   # the Robot protocol
    robot.true_contact_wrench()    # (A, 6) the simulator's truth of the latest state (traces only)
    robot.outcome()                # the episode as evaluation judges it (success, peak forces, ...)
    robot.close()

Timeline of the robot process, control tick n at d_n = epoch + n / control_hz (host clock):
  at d_n             publish state n (pose, gripper, estimated and true wrench; frames on frame
                     ticks, sim.cameras: 30 Hz) stamped d_n, the time the physics state describes;
  at d_n + deadline  take the latest command received (realtime.command_deadline_ms after the
                     state), else keep the previous one (a tick the robot held: `held_ticks`), and
                     step the physics one control tick (10 ms, the impedance controller's 100 Hz) to
                     state n + 1, rendering frames on frame ticks, all before d_{n+1}.
So a loop that reads state n soon after d_n and answers before the deadline commands tick n exactly
as the simulated-time loop does (fdl.deploy.loop: tick n's command is from tick n's observation). A
state published later than realtime.tick_phase_ms after its d_n counts as `late_ticks` (the tick may
have read the previous state); a process that falls behind steps on without waiting to catch up.

The episode is judged as evaluation judges it (fdl.deploy.loop.EpisodeEnd, ContactPeaks): success
held for deploy.hold_success_s, failure or the time limit; the peaks of the filtered estimated and
of the true contact force until then. The robot keeps running after the episode ends (the run lasts
as long as it was asked to).
stop(): the process holds the pose measured when the stop arrived and ignores every later command.
The safety reflex (sim's) and an invalid command stop it likewise and report a fault.
"""

from __future__ import annotations

import shutil
import tempfile
import threading
import time
from dataclasses import dataclass

import numpy as np
import zmq

from fdl.deploy.loop import AgentConfig, ContactPeaks, EpisodeEnd, hold_command
from fdl.evaluate.rollouts import env_config
from fdl.runtime import processes
from fdl.runtime.clock import sleep_until
from fdl.runtime.robot import Frames, Proprio, Wrench
from fdl.runtime.wire import Message, decode, encode
from sim import Command, make_env

POLL_S = 0.1  # how often the idle process looks at its parent and its commands before the start


@dataclass(frozen=True)
class SimulatedCell:
    """What the robot process builds and how it keeps time."""

    task: str
    variant: str
    # the env's reset seed: initial state, hidden parameters, wrench noise (as
    # evaluation's trial seed)
    seed: int
    image_size: int
    approach_guard: bool
    agent: AgentConfig  # control rate and the episode end (hold_success_s, time_limit_s)
    tick_phase_s: float  # a state later than this after its tick is late
    command_deadline_s: float  # when after its state tick the robot takes the latest command
    # the robot process's SCHED_FIFO priority (realtime.control_priority; None: normal)
    priority: int | None = None


class _Cell:
    """The robot process: the env and the timeline of the module doc."""

    def __init__(self, cell: SimulatedCell, state: zmq.Socket, commands: zmq.Socket):
        self.cell, self.state, self.commands = cell, state, commands
        self.env = make_env(
            cell.task,
            variant=cell.variant,
            seed=cell.seed,
            cameras=True,
            config=env_config(cell.image_size, cell.approach_guard),
        )
        self.period = 1.0 / cell.agent.control_hz
        self.stopped, self.fault = False, None
        self.late_ticks = self.held_ticks = 0
        self.cpu_start = time.process_time()  # reset at the start: cpu_s is the run's CPU time

    def _publish(self, kind: str, fields: dict, arrays: dict | None = None) -> None:
        try:
            self.state.send_multipart(encode(kind, fields, arrays), zmq.NOBLOCK)
        except (
            zmq.Again
        ):  # nobody reads (the queue is full): the reader wants the latest state only
            pass

    def _publish_state(self, obs: dict, stamp: float, tick: int, episode: dict | None) -> None:
        arrays = {
            "tcp_pos": obs["tcp_pos"],
            "tcp_rot": obs["tcp_rot"],
            "gripper": obs["gripper"],
            "wrench": obs["wrench"],
            "true_wrench": self.env.true_contact_wrench(),
        }
        arrays |= {f"image/{name}": frame for name, frame in obs.get("images", {}).items()}
        self._publish(
            "state",
            {
                "time": stamp,
                "tick": tick,
                "stopped": self.stopped,
                "fault": self.fault,
                "late_ticks": self.late_ticks,
                "held_ticks": self.held_ticks,
                "episode": episode,
                "cpu_s": time.process_time() - self.cpu_start,
            },
            arrays,
        )

    def _episode(self, end: EpisodeEnd, peaks: ContactPeaks, tick: int, ended: bool) -> dict:
        success, failed, completion_s = end.outcome()
        return {
            "ended": ended,
            "success": success,
            "failed": failed,
            "safety_stop": bool(self.env.safety_stopped()),
            "completion_s": completion_s,
            "peak_force_n": peaks.filtered,
            "peak_true_force_n": peaks.true,
            "duration_s": tick * self.period,
        }

    def _wait_start(self) -> float | None:
        """The epoch of the start message (None: closed, or the parent is gone)."""
        while processes.parent_alive():
            if self.commands.poll(int(1000 * POLL_S)):
                message = decode(self.commands.recv_multipart())
                if message.kind == "start":
                    return float(message.fields["epoch"])
                if message.kind == "close":
                    return None
        return None

    def _take_commands(self, command: Command, obs: dict) -> tuple[Command, bool, bool]:
        """(the command to apply, whether a fresh one came, whether to close) after draining
        the command queue."""
        fresh = False
        while self.commands.poll(0):
            message = decode(self.commands.recv_multipart(zmq.NOBLOCK))
            if message.kind == "close":
                return command, fresh, True
            if message.kind == "stop" and not self.stopped:
                self.stopped, command = True, hold_command(obs)
            elif message.kind == "command" and not self.stopped:
                a = message.arrays
                command, fresh = Command(a["pos"], a["rot"], a["gripper"]), True
        return command, fresh, False

    def run(self) -> None:
        cell, env = self.cell, self.env
        obs = env.reset(seed=cell.seed)
        command = hold_command(obs)
        end, peaks = EpisodeEnd(env, cell.agent), ContactPeaks(env.n_arms, cell.agent.control_hz)
        self._publish("ready", {"n_arms": env.n_arms, "instruction": env.task.instruction})
        # the current state: the runtime warms up on it
        self._publish_state(obs, time.perf_counter(), 0, None)
        epoch = self._wait_start()
        if epoch is None:
            return
        self.cpu_start = time.process_time()
        tick, episode = 0, None
        while True:
            due = epoch + tick * self.period
            sleep_until(due)
            self.late_ticks += time.perf_counter() > due + cell.tick_phase_s
            if (
                episode is None or not episode["ended"]
            ):  # observed like evaluation until the episode ends
                peaks.update(obs["wrench"], env.true_contact_wrench())
                episode = self._episode(end, peaks, tick, end.over(tick))
            self._publish_state(obs, due, tick, episode)
            sleep_until(due + cell.command_deadline_s)
            command, fresh, close = self._take_commands(command, obs)
            if close or (tick % 10 == 0 and not processes.parent_alive()):
                return
            self.held_ticks += not (fresh or self.stopped)
            try:
                obs = env.step(command)
            except ValueError as err:  # an invalid command: the robot stops
                self.fault, self.stopped = f"invalid command: {err}", True
                command = hold_command(obs)
                obs = env.step(command)
            if env.safety_stopped() and not self.stopped:
                self.fault, self.stopped = (
                    "the safety reflex stopped the arm (contact force above its threshold)",
                    True,
                )
            if not episode["ended"]:
                end.stepped(tick + 1)
            tick += 1


def _run_cell(cell: SimulatedCell, state_endpoint: str, command_endpoints: tuple[str, ...]) -> None:
    """The robot process's main function. It connects to the parent's sockets (a connecting socket
    queues what it sends until the connection stands, so no message of the start is lost)."""
    context = processes.zmq_context(cell.priority)
    state, commands = context.socket(zmq.PUSH), context.socket(zmq.PULL)
    for socket in (state, commands):
        socket.setsockopt(zmq.LINGER, 0)
    state.connect(state_endpoint)
    for endpoint in command_endpoints:
        commands.connect(endpoint)
    cell_loop = None
    try:
        cell_loop = _Cell(cell, state, commands)
        with processes.realtime_priority(cell.priority):
            cell_loop.run()
    finally:
        if cell_loop is not None:
            cell_loop.env.close()
        state.close()
        commands.close()
        context.term()


class SimulatedRobot:
    """The Robot protocol (fdl.runtime.robot) over the robot process (see the module doc)."""

    def __init__(self, cell: SimulatedCell):
        self.cell = cell
        self._folder = tempfile.mkdtemp(prefix="fdl-robot-")
        endpoints = {name: f"ipc://{self._folder}/{name}" for name in ("state", "command", "stop")}
        self._context = processes.zmq_context(cell.priority)
        self._state = self._socket(zmq.PULL, endpoints["state"])
        self._commands = self._socket(zmq.PUSH, endpoints["command"])
        # stop() may come from the watchdog's thread
        self._stops = self._socket(zmq.PUSH, endpoints["stop"])
        self._stop_lock = threading.Lock()
        self.process = processes.start_child(
            _run_cell,
            (cell, endpoints["state"], (endpoints["command"], endpoints["stop"])),
            "fdl-simulated-robot",
        )
        self._latest: Message | None = None
        self._frames: Frames | None = None
        self.n_arms: int | None = None
        self.instruction: str | None = None

    def _socket(self, kind: int, endpoint: str) -> zmq.Socket:
        socket = self._context.socket(kind)
        socket.setsockopt(zmq.LINGER, 0)
        socket.bind(endpoint)
        return socket

    def wait_ready(self, timeout_s: float) -> None:
        """Block until the robot process has built and reset its env."""
        deadline = time.perf_counter() + timeout_s
        while time.perf_counter() < deadline:
            if processes.exited(self.process):
                raise RuntimeError(
                    "the simulated robot exited during start-up (exit code "
                    f"{self.process.exitcode})"
                )
            if self._state.poll(int(1000 * POLL_S)):
                message = decode(self._state.recv_multipart())
                if message.kind == "ready":
                    self.n_arms, self.instruction = (
                        int(message.fields["n_arms"]),
                        str(message.fields["instruction"]),
                    )
                    return
        raise RuntimeError(
            f"the simulated robot was not ready within {timeout_s:g} s (realtime.startup_timeout_s)"
        )

    def start(self, epoch: float) -> None:
        self._commands.send_multipart(encode("start", {"epoch": float(epoch)}))

    def _drain(self) -> Message | None:
        while self._state.poll(0):
            message = decode(self._state.recv_multipart(zmq.NOBLOCK))
            if message.kind == "state":
                self._latest = message
                images = {
                    n.removeprefix("image/"): v
                    for n, v in message.arrays.items()
                    if n.startswith("image/")
                }
                if images:
                    self._frames = Frames(float(message.fields["time"]), images)
        return self._latest

    def proprio(self) -> Proprio | None:
        m = self._drain()
        return (
            None
            if m is None
            else Proprio(
                float(m.fields["time"]),
                m.arrays["tcp_pos"],
                m.arrays["tcp_rot"],
                m.arrays["gripper"],
            )
        )

    def wrench(self) -> Wrench | None:
        m = self._drain()
        return None if m is None else Wrench(float(m.fields["time"]), m.arrays["wrench"])

    def frames(self) -> Frames | None:
        self._drain()
        return self._frames

    def true_contact_wrench(self) -> np.ndarray | None:
        """(A, 6) the simulator's true contact wrench of the latest state (None before one)."""
        return None if self._latest is None else self._latest.arrays["true_wrench"]

    def status(self) -> dict:
        """The robot process's counters of the latest state: tick, late_ticks, held_ticks, stopped,
        fault and cpu_s (the process's CPU time since the start)."""
        fields = {} if self._latest is None else self._latest.fields
        return {
            k: fields.get(k)
            for k in ("tick", "late_ticks", "held_ticks", "stopped", "fault", "cpu_s")
        }

    def outcome(self) -> dict | None:
        """The episode as evaluation judges it, as of the latest state (None before
        the run's first)."""
        return None if self._latest is None else self._latest.fields["episode"]

    def episode_ended(self) -> bool:
        outcome = self.outcome()
        return outcome is not None and bool(outcome["ended"])

    def send(self, command: Command) -> None:
        arrays = {
            "pos": np.asarray(command.pos, np.float64),
            "rot": np.asarray(command.rot, np.float64),
            "gripper": np.asarray(command.gripper, np.float64),
        }
        try:
            self._commands.send_multipart(encode("command", {}, arrays), zmq.NOBLOCK)
        except zmq.Again:  # the robot process is gone or stuck: fault() reports it at the next tick
            pass

    def stop(self) -> None:
        with self._stop_lock:
            try:
                self._stops.send_multipart(encode("stop"), zmq.NOBLOCK)
            except zmq.Again:  # no robot process to stop any more
                pass

    def fault(self) -> str | None:
        if processes.exited(self.process):
            return f"the simulated robot's process exited (exit code {self.process.exitcode})"
        return None if self._latest is None else self._latest.fields.get("fault")

    def close(self) -> None:
        """Tell the process to close, end it (fdl.runtime.processes) and release the sockets."""
        try:
            self._commands.send_multipart(encode("close"), zmq.NOBLOCK)
        except zmq.ZMQError:
            pass
        processes.end_child(self.process)
        for socket in (self._state, self._commands, self._stops):
            socket.close()
        self._context.term()
        shutil.rmtree(self._folder, ignore_errors=True)
