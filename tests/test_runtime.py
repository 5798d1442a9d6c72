"""The wall-clock runtime (fdl.runtime): the tick scheduler, the wire format, the teacher server,
the control loop's executor rules on the wall clock, the watchdog and a shutdown that leaves no
process behind. Fast: a fake analytic policy, a fake robot and fake-policy teacher servers
(tests/runtime_fakes.py); the simulator's robot and real networks are in the slow tests."""

import functools
import math
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import zmq
from omegaconf import OmegaConf
from runtime_fakes import START_POS, FakePolicy, FakeRobot
from untrained import untrained_policy

from fdl.config import ConfigError, compose
from fdl.deploy.inputs import WrenchHistory, reference_noise
from fdl.deploy.loop import AgentConfig, hold_command
from fdl.deploy.reference import Reference
from fdl.deploy.trace import SOURCES
from fdl.models.prefix import Prefix
from fdl.runtime import processes
from fdl.runtime.clock import TickClock
from fdl.runtime.control import ControlLoop, LoopSettings
from fdl.runtime.run import run_realtime
from fdl.runtime.simulated import SimulatedCell, SimulatedRobot
from fdl.runtime.teacher_server import TeacherClient, fingerprint, start_local_server
from fdl.runtime.wire import WireError, decode, encode, reference_arrays, reference_from
from sim import Command

ROOT = Path(__file__).resolve().parents[1]
K_OVER_FA = 5 / 30.0  # a student result's life: K steps at f_A


def settings(student_hz=100.0, missed=10_000, teacher_timeout_s=30.0) -> LoopSettings:
    """The loop's settings; the 9 ms deadline keeps a loaded test machine from missing
    deadlines by itself."""
    return LoopSettings(
        AgentConfig(student_hz=student_hz),
        tick_phase_s=0.001,
        command_deadline_s=0.009,
        watchdog_missed_ticks=missed,
        teacher_timeout_s=teacher_timeout_s,
    )


def realtime_section(**overrides):
    return OmegaConf.merge(compose().realtime, overrides)


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.fixture(scope="module")
def server():
    """One fake-policy teacher server (20 ms per reference) for the module; tests connect
    their own clients."""
    client = start_local_server(
        functools.partial(FakePolicy, reference_s=0.02), 0.0, 1, 120.0, fingerprint(FakePolicy())
    )
    yield client
    client.close()


@pytest.fixture(scope="module")
def slow_server():
    """A fake-policy teacher server that holds every reply until 700 ms after its query
    (the emulated delay)."""
    client = start_local_server(FakePolicy, 700.0, 1, 120.0, fingerprint(FakePolicy()))
    yield client
    client.close()


# --- the tick scheduler ---------------------------------------------------------------------------


class FakeClock:
    """A clock whose sleeps overshoot by up to 0.4 ms (seeded), and work that takes
    what a test says."""

    def __init__(self):
        self.now, self.rng = 100.0, np.random.default_rng(0)

    def __call__(self):
        return self.now

    def sleep(self, seconds):
        self.now += seconds + self.rng.uniform(0.0, 4e-4)


def test_ticks_keep_absolute_deadlines_and_skip_instead_of_catching_up():
    clock = FakeClock()
    ticks = TickClock(100.5, 0.01, clock, clock.sleep)
    seen = []
    for i in range(2000):
        tick = ticks.next()
        seen.append(tick)
        # one tick runs 3.25 periods
        clock.now += 0.0325 if i == 500 else clock.rng.uniform(0.0, 0.005)
    index = np.array([t.index for t in seen])
    lateness = np.array([t.started - t.due for t in seen])
    # due from the index: nothing accumulates
    assert all(t.due == 100.5 + t.index * 0.01 for t in seen)
    # only the overshoot of one sleep
    assert lateness.min() >= 0.0 and np.delete(lateness, 501).max() <= 4e-4
    assert 0.002 < lateness[501] < 0.003  # the tick due when the long one ended runs at once, late
    steps = np.diff(index)
    # the two whose period passed are skipped, not run in a burst
    assert seen[501].skipped == 2 and steps[500] == 3
    assert (np.delete(steps, 500) == 1).all() and seen[-1].index == 2001
    # 2000 ticks later still on the grid: no drift
    assert seen[-1].started - (100.5 + 2001 * 0.01) <= 4e-4


# --- the wire -------------------------------------------------------------------------------------


def test_a_reference_and_a_query_survive_the_zmq_round_trip_exactly():
    g = torch.Generator().manual_seed(0)
    reference = Reference(
        torch.randn(50, 20, generator=g, dtype=torch.float64),
        torch.randn(2, 3, dtype=torch.float64),
        torch.randn(2, 3, 3, dtype=torch.float64),
        0.21000000000000002,
        Prefix(torch.randn(1, 7, 32, generator=g), torch.tensor([[True] * 6 + [False]])),
    )
    history = WrenchHistory(0.1, 100.0, 2)
    for i in range(40):
        history.append(i / 100.0, np.random.default_rng(i).normal(size=(2, 6)))
    arrays = {
        "image/external": np.random.default_rng(1).integers(0, 255, (64, 64, 3), dtype=np.uint8),
        **{f"history_{k}": v for k, v in history.snapshot().items()},
    }
    context = zmq.Context()
    a, b = context.socket(zmq.PAIR), context.socket(zmq.PAIR)
    a.bind("inproc://wire")
    b.connect("inproc://wire")
    try:
        a.send_multipart(
            encode(
                "reference",
                {"query_time": reference.query_time, "id": 3},
                reference_arrays(reference),
            )
        )
        back = reference_from(decode(b.recv_multipart()))
        a.send_multipart(
            encode("query", {"t": 0.39, "instruction": "insert", "seed": 2**31 + 5}, arrays)
        )
        query = decode(b.recv_multipart())
    finally:
        a.close()
        b.close()
        context.term()
    for name in ("chunk", "state_pos", "state_rot"):
        x, y = getattr(reference, name), getattr(back, name)
        assert x.dtype == y.dtype and torch.equal(x, y)
    assert back.query_time == reference.query_time
    assert all(
        torch.equal(getattr(back.context, k), getattr(reference.context, k))
        for k in ("tokens", "mask")
    )
    assert query.kind == "query" and query.fields == {
        "t": 0.39,
        "instruction": "insert",
        "seed": 2**31 + 5,
    }
    assert all(
        query.arrays[k].dtype == v.dtype and np.array_equal(query.arrays[k], v, equal_nan=True)
        for k, v in arrays.items()
    )
    rebuilt = WrenchHistory(0.1, 100.0, 2)
    rebuilt.load({k: query.arrays[f"history_{k}"] for k in ("times", "values", "first")})
    for t in (0.31, 0.39, 0.5):  # grids within the kept samples (0.21-0.39 s)
        assert all(
            np.array_equal(x, y) for x, y in zip(rebuilt.raw(t), history.raw(t), strict=True)
        )


def test_malformed_messages_are_refused_by_name():
    good = encode("query", {"t": 1.0}, {"x": np.zeros(3)})
    for frames, match in (
        ([b"{not json"], "not JSON"),
        ([b'{"format": "other"}'], "not an fdl-wire"),
        ([good[0]], "lists 1 arrays, the message carries 0"),
        ([good[0], b"\0" * 23], "23 bytes"),
        ([good[0].replace(b"float64", b"object"), good[1]], "dtype 'object'"),
    ):
        with pytest.raises(WireError, match=match):
            decode(frames)
    with pytest.raises(WireError, match="dtype object"):
        encode("query", {}, {"x": np.array([None])})


# --- the teacher server ---------------------------------------------------------------------------


def test_the_server_answers_what_the_policy_answers_for_the_same_inputs(server):
    client = TeacherClient(server.endpoint)
    history = WrenchHistory(0.1, 100.0, 1)
    for i in range(15):
        history.append(i / 100.0, np.full((1, 6), 0.5 * i))
    obs = {
        "tcp_pos": START_POS,
        "tcp_rot": np.eye(3)[None],
        "gripper": np.array([0.25]),
        "images": {"external": np.arange(48, dtype=np.uint8).reshape(4, 4, 3)},
    }
    try:
        client.send(4, 0.14, obs, "insert the usb plug", history, seed=100000)
        assert client.busy and client.pending_since is not None
        deadline = time.perf_counter() + 60.0
        while (reply := client.poll()) is None:
            assert time.perf_counter() < deadline
            time.sleep(0.002)
    finally:
        client.close()
    local = FakePolicy().reference(
        0.14, obs, "insert the usb plug", history, reference_noise(100000, 4, (20, 10))
    )
    for name in ("chunk", "state_pos", "state_rot"):
        assert torch.equal(getattr(reply.reference, name), getattr(local, name))
    assert (
        torch.equal(reply.reference.context.tokens, local.context.tokens)
        and reply.reference.query_time == 0.14
    )
    assert not client.busy and client.pending_since is None
    assert reply.compute_ms >= 20.0 and reply.latency_s * 1000.0 >= reply.compute_ms


def test_a_server_of_other_models_is_refused(server):
    other = FakePolicy()
    other.normalizer.action_std.fill_(2.0)
    client = TeacherClient(server.endpoint)
    try:
        with pytest.raises(ValueError, match="other models"):
            client.wait_ready(60.0, fingerprint(other))
        client.wait_ready(60.0, fingerprint(FakePolicy()))
    finally:
        client.close()


def test_the_emulated_delay_holds_each_reply_until_its_time(slow_server):
    client = TeacherClient(slow_server.endpoint)
    obs = {
        "tcp_pos": START_POS,
        "tcp_rot": np.eye(3)[None],
        "gripper": np.array([0.5]),
        "images": {"external": np.zeros((4, 4, 3), np.uint8)},
    }
    try:
        replies = []
        for k in range(2):
            client.send(k, 0.2 * k, obs, "insert", WrenchHistory(0.1, 100.0, 1), seed=1)
            while (reply := client.poll()) is None:
                time.sleep(0.001)
            replies.append(reply)
    finally:
        client.close()
    assert all(
        r.latency_s >= 0.7 and r.compute_ms + r.held_ms >= 699.9 and r.held_ms > 500.0
        for r in replies
    )


def test_real_time_scheduling_is_applied_inside_its_block_and_restored_or_refused_by_name():
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    with processes.realtime_priority(None):
        assert os.sched_getscheduler(0) == before[0]
    try:
        with processes.realtime_priority(7):
            inside = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
            seen = []
            thread = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0)))
            thread.start()
            thread.join()
        assert inside == (os.SCHED_FIFO, 7) and seen == [
            os.SCHED_FIFO
        ]  # threads started inside inherit it
        threads = lambda: {int(t.name) for t in Path("/proc/self/task").iterdir()}  # noqa: E731
        others = threads()
        # the transport's I/O threads too (started with the first socket)
        context = processes.zmq_context(7)
        context.socket(zmq.PUSH).close()
        io = threads() - others

        def fifo():
            policy = (os.SCHED_FIFO, 7)
            return all(
                (os.sched_getscheduler(t), os.sched_getparam(t).sched_priority) == policy
                for t in io
            )

        deadline = time.perf_counter() + 5.0  # each I/O thread applies it as it starts
        while not fifo() and time.perf_counter() < deadline:
            time.sleep(0.01)
        assert io and fifo()
        context.term()
    except ValueError as err:  # a user without CAP_SYS_NICE or an rtprio limit
        assert "realtime.control_priority=7" in str(
            err
        ) and "realtime.control_priority=null" in str(err)
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    for bad in (0, 100):
        with pytest.raises(ConfigError, match="control_priority"):
            compose([], [f"realtime.control_priority={bad}"])


@pytest.mark.parametrize(
    "device, problem",
    [
        ("gpu0", "Invalid device string"),
        (f"cuda:{torch.cuda.device_count()}", "is not usable here"),
    ],
)
def test_a_teacher_device_this_machine_lacks_is_refused_before_anything_starts(
    device, problem, capsys
):
    from fdl.cli import main
    from fdl.deploy.policy import usable_device

    assert usable_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match=problem):
        usable_device(device)
    with pytest.raises(ValueError, match=problem):
        run_realtime(
            FakePolicy,
            FakeRobot(),
            realtime_section(teacher_device=device),
            settings(),
            0,
            seconds=1.0,
        )
    assert main(["deploy", "teacher-server", "smoke", "--device", device]) == 2
    assert problem in capsys.readouterr().err


# --- the control loop on the wall clock -----------------------------------------------------------


def test_the_executor_rules_hold_on_the_wall_clock(server):
    """Before the first reference arrives the robot holds its first pose; a reference is used only
    from the tick that received it; every student step is executed inside its life and never after
    it (expired steps give way to the latest reference alone); a tick without a fresh result repeats
    the held step exactly."""
    robot, policy = FakeRobot(), FakePolicy()
    client = TeacherClient(server.endpoint)
    try:
        result = ControlLoop(
            robot, client, policy, settings(student_hz=5.0), robot.instruction, seed=7
        ).run(seconds=1.6)
    finally:
        client.close()
    trace, refs = result.trace, result.references
    t, source, rid, qid, step = (
        trace[k] for k in ("time", "source", "reference_id", "query_id", "step")
    )
    assert result.stopped_by is None and len(refs) >= 3 and len(policy.queries) >= 3
    first = np.flatnonzero(source != SOURCES.index("hold"))[0]
    assert (source[:first] == SOURCES.index("hold")).all() and t[first] >= refs[0][1] - 1e-9
    assert np.allclose(trace["command_pos"][:first], START_POS)  # the first state's pose, held
    ready = np.array([r[1] for r in refs])
    # never before arrival
    assert all(ready[r] <= ti + 1e-9 for r, ti in zip(rid[first:], t[first:], strict=True))
    starts = dict(policy.queries)
    student, reference = source == SOURCES.index("student"), source == SOURCES.index("reference")
    for i in np.flatnonzero(student):
        age = t[i] - starts[qid[i]]
        # from the tick after the query, never after its last step
        assert 0 < age < K_OVER_FA - 1e-9
        # paired with the latest at its start
        assert rid[i] == np.searchsorted(ready, starts[qid[i]] + 1e-9) - 1
    for i in np.flatnonzero(
        reference
    ):  # the fallback: the latest reference alone, never a stale one
        assert rid[i] == np.searchsorted(ready, t[i] + 1e-9) - 1
    assert student.any()
    expired = [
        i
        for i in np.flatnonzero(reference)
        if (before := [s for s in starts.values() if s < t[i]])
        and max(before) + K_OVER_FA <= t[i] + 1e-9
    ]
    assert expired, "the 200 ms student period leaves ticks whose last result has expired"
    same = (qid[1:] == qid[:-1]) & (step[1:] == step[:-1]) & student[1:] & student[:-1]
    assert same.any() and np.array_equal(
        trace["command_pos"][1:][same], trace["command_pos"][:-1][same]
    )
    summary = result.summary()
    assert summary["ticks"] == 160 and summary["reference_updates"] == len(refs)
    assert summary["student_queries"] == len(policy.queries) and summary[
        "tick_period_ms_p50"
    ] == pytest.approx(10, abs=1)


def test_the_runtime_commands_what_the_simulated_loops_order_commands(server):
    """The same events (references ready at their ticks, student results ready when they were)
    replayed through a fresh executor in the simulated loop's order (queries before the command,
    nothing composed ahead) give every tick the runtime's command: sending first and composing ahead
    change no decision."""
    robot, policy = FakeRobot(), FakePolicy()
    client = TeacherClient(server.endpoint)
    try:
        result = ControlLoop(
            robot, client, policy, settings(student_hz=50.0), robot.instruction, seed=3
        ).run(seconds=1.5)
    finally:
        client.close()
    trace, timing, refs = result.trace, result.timing, result.references
    assert len(refs) >= 3 and len(policy.queries) >= 20
    replay = FakePolicy().executor
    starts = {start: qid for qid, start in policy.queries}
    ready = {
        timing["index"][i] * 0.01: timing["student_ready_s"][i] for i in range(timing["index"].size)
    }
    sent = np.isfinite(timing["sent_s"])
    for row, t in enumerate(timing["index"][sent] * 0.01):
        for k, (t_k, ready_at) in enumerate(refs):
            if abs(ready_at - t) < 1e-9:
                chunk = FakePolicy().reference(
                    t_k,
                    {
                        "images": {"external": np.zeros((4, 4, 3), np.uint8)},
                        "tcp_pos": START_POS,
                        "tcp_rot": np.eye(3)[None],
                        "gripper": np.array([0.5]),
                    },
                    "",
                    WrenchHistory(0.1, 100.0, 1),
                    reference_noise(3, k, (20, 10)),
                )
                replay.submit_reference(chunk, ready_time=t)
        if t in starts:
            query = replay.start_student_query(t)
            assert query.id == starts[t]
            replay.complete_student_query(
                query.id, (torch.zeros(5, 9), torch.zeros(5, 9)), ready_time=ready[t]
            )
        cmd = replay.command(t)
        assert SOURCES.index("hold" if cmd is None else cmd.source) == trace["source"][row]
        if cmd is not None:
            assert (cmd.reference_id, cmd.query_id if cmd.query_id is not None else -1) == (
                trace["reference_id"][row],
                trace["query_id"][row],
            )
            assert np.array_equal(cmd.pos.numpy(), trace["command_pos"][row])


def test_the_watchdog_stops_the_robot_after_missed_deadlines(server):
    # from tick 50 on every command comes after its 9 ms deadline
    robot = FakeRobot(slow_from=(50, 0.012))
    client = TeacherClient(server.endpoint)
    try:
        result = ControlLoop(
            robot, client, FakePolicy(), settings(missed=20), robot.instruction, seed=0
        ).run(seconds=10)
    finally:
        client.close()
    assert result.stopped_by == "deadlines" and robot.stops
    slow_start = robot.epoch + 0.5
    # 20 periods (missed or skipped ticks) later
    assert slow_start + 0.19 < robot.stops[0] < slow_start + 0.5
    missed = result.timing["missed"][result.timing["index"] >= 50]
    # the watchdog trips on the clock, in its own thread, as the 20th deadline passes: the tick of
    # that deadline may be the one the loop meets the trip at and never runs, so the loop has
    # counted (missed or skipped) at least 19 of them
    assert missed.all() and result.summary()["missed_ticks"] >= 19


def test_the_watchdog_stops_the_robot_while_the_loop_hangs(server):
    robot, policy = FakeRobot(), FakePolicy(hang={10: 1.5})
    client = TeacherClient(server.endpoint)
    try:
        result = ControlLoop(
            robot, client, policy, settings(missed=20), robot.instruction, seed=0
        ).run(seconds=10)
    finally:
        client.close()
    hang_start = robot.epoch + dict(policy.queries)[10]
    # while it hangs
    assert result.stopped_by == "deadlines" and hang_start < robot.stops[0] < hang_start + 1.0


def test_the_watchdog_stops_the_robot_when_the_teacher_process_dies():
    client = start_local_server(
        functools.partial(FakePolicy, reference_s=0.02), 0.0, 1, 120.0, fingerprint(FakePolicy())
    )
    pid, robot = client.process.pid, FakeRobot()
    killed = []
    killer = threading.Timer(
        1.0, lambda: (killed.append(time.perf_counter()), os.kill(pid, signal.SIGKILL))
    )
    killer.start()
    try:
        result = ControlLoop(
            robot, client, FakePolicy(), settings(), robot.instruction, seed=0
        ).run(seconds=20)
    finally:
        killer.cancel()
        client.close()
    assert result.stopped_by == "teacher" and "exited" in result.stop_reason
    assert killed and 0 < robot.stops[0] - killed[0] < 0.5 and gone(pid)


def test_an_unanswered_query_stops_the_robot_after_the_teacher_timeout(slow_server):
    robot, client = FakeRobot(), TeacherClient(slow_server.endpoint)
    try:
        result = ControlLoop(
            robot, client, FakePolicy(), settings(teacher_timeout_s=0.5), robot.instruction, seed=0
        ).run(seconds=20)
    finally:
        client.close()
    assert result.stopped_by == "teacher" and "not answered within 0.5 s" in result.stop_reason
    assert robot.epoch + 0.5 < robot.stops[0] < robot.epoch + 1.5


# --- shutdown -------------------------------------------------------------------------------------


@pytest.fixture
def started(monkeypatch):
    """The processes fdl.runtime starts during a test."""
    children, start = [], processes.start_child
    monkeypatch.setattr(
        processes, "start_child", lambda *args: children.append(start(*args)) or children[-1]
    )
    return children


def test_ctrl_c_ends_the_run_and_every_child_process(started):
    robot = FakeRobot(interrupt_at=60)
    deployed = run_realtime(FakePolicy, robot, realtime_section(), settings(), seed=0, seconds=20.0)
    assert deployed.result.stopped_by == "interrupt" and deployed.result.summary()["ticks"] >= 60
    assert robot.stops and robot.closed and len(started) == 1
    assert all(p.exitcode is not None and gone(p.pid) for p in started)
    assert not set(multiprocessing.active_children()) & set(started)


def test_an_error_ends_every_child_process_and_stops_the_robot(started):
    robot = FakeRobot()
    with pytest.raises(RuntimeError, match="student query 25 failed"):
        run_realtime(
            functools.partial(FakePolicy, fail_at=25),
            robot,
            realtime_section(),
            settings(),
            seed=0,
            seconds=20.0,
        )
    assert robot.stops and robot.closed and len(started) == 1
    assert all(p.exitcode is not None and gone(p.pid) for p in started)
    assert not set(multiprocessing.active_children()) & set(started)


SIGNAL_SCRIPT = """
import sys, time
sys.path.insert(0, {tests!r})
from runtime_fakes import FakePolicy, FakeRobot
from fdl.runtime import processes
from fdl.runtime.run import run_realtime
from fdl.runtime.simulated import SimulatedCell, SimulatedRobot
from test_runtime import realtime_section, settings

start = processes.start_child
def announce(*args):
    process = start(*args)
    print("child", process.pid, flush=True)
    return process
processes.start_child = announce

class Announcing(FakeRobot):
    def start(self, epoch):
        super().start(epoch)
        print("running", flush=True)

deployed = run_realtime(FakePolicy, Announcing(), realtime_section(), settings(), seed=0, seconds=60.0)
print("stopped_by", deployed.result.stopped_by, flush=True)
"""  # noqa: E501


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_a_signal_to_the_runtime_ends_it_and_its_children(signum):
    """Ctrl-C and SIGTERM end the run through its shutdown; after a SIGKILL the
    children end themselves."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    process = subprocess.Popen(
        [sys.executable, "-c", SIGNAL_SCRIPT.format(tests=str(ROOT / "tests"))],
        env=env,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    children = []
    try:
        for line in process.stdout:
            if line.startswith("child"):
                children.append(int(line.split()[1]))
            if line.startswith("running"):
                break
        time.sleep(0.5)
        process.send_signal(signum)
        out, _ = process.communicate(timeout=60)
    finally:
        process.kill()
    assert children
    if signum != signal.SIGKILL:
        assert "stopped_by interrupt" in out and process.returncode == 0
    deadline = time.perf_counter() + 5.0
    while not all(gone(pid) for pid in children) and time.perf_counter() < deadline:
        time.sleep(0.1)
    assert all(gone(pid) for pid in children)


# --- the simulated robot and real networks --------------------------------------------------------


@pytest.mark.slow
def test_the_simulated_robot_keeps_real_time_and_obeys_commands_and_stop():
    robot = SimulatedRobot(
        SimulatedCell("usb_insertion", "default", 100000, 32, False, AgentConfig(), 0.001, 0.005)
    )
    try:
        robot.wait_ready(300.0)
        assert robot.n_arms == 1 and robot.instruction == "insert the usb plug into the port"
        time.sleep(0.1)
        # the state is readable before the start, stamped when it was published
        current = robot.proprio()
        assert (
            current is not None and current.time < time.perf_counter() and robot.outcome() is None
        )
        epoch = time.perf_counter() + 0.3
        robot.start(epoch)
        ticks, states, frames, first = TickClock(epoch + 0.001, 0.01), {}, set(), None
        for _ in range(80):
            ticks.next()
            state, frame = robot.proprio(), robot.frames()
            if state is None or state.time < epoch:  # before the start: the state it warms up on
                continue
            first = first or state
            states[round((state.time - epoch) / 0.01)] = state
            if frame is not None and frame.time >= epoch:
                frames.add(round((frame.time - epoch) / 0.01))
                assert frame.images["external"].shape == (32, 32, 3)
            robot.send(Command(first.tcp_pos + [0.0, 0.0, 0.02], first.tcp_rot, first.gripper))
        assert len(states) >= 40 and all(
            abs(s.time - (epoch + n * 0.01)) < 1e-9 for n, s in states.items()
        )
        assert len(frames) >= 10 and frames <= {
            math.ceil(k * 100 / 30 - 1e-9) for k in range(40)
        }  # 30 Hz ticks
        # it followed the command
        assert states[max(states)].tcp_pos[0, 2] - first.tcp_pos[0, 2] > 0.005
        robot.stop()
        time.sleep(0.2)
        held = robot.proprio().tcp_pos.copy()
        for _ in range(30):
            robot.send(Command(first.tcp_pos - [0.0, 0.0, 0.05], first.tcp_rot, first.gripper))
            time.sleep(0.01)
        assert np.abs(robot.proprio().tcp_pos - held).max() < 1e-3 and robot.status()["stopped"]
        assert robot.outcome()["ended"] is False and robot.fault() is None
    finally:
        robot.close()
    assert gone(robot.process.pid)


def smoke_policy():
    """The untrained smoke-profile policy of tests/untrained.py (seeded: every process builds
    the same networks)."""
    return untrained_policy(compose(["smoke"]))


@pytest.mark.slow
def test_the_served_reference_is_the_policys_own_bit_for_bit(one_torch_thread):
    from sim import make_env
    from sim.recorder import RecorderConfig

    policy = smoke_policy()
    client = start_local_server(smoke_policy, 0.0, 1, 300.0, fingerprint(policy))
    env = make_env("usb_insertion", cameras=True, config=RecorderConfig.with_image_size(32).env)
    try:
        obs, history = env.reset(seed=100000), policy.history()
        for tick in range(4):
            history.append(tick / 100.0, obs["wrench"])
            obs = env.step(hold_command(obs)) if tick < 3 else obs
        obs = {**obs, "images": env.cameras.render(env.data)}
        client.send(2, 0.03, obs, env.task.instruction, history, seed=100000)
        while (reply := client.poll()) is None:
            time.sleep(0.005)
    finally:
        env.close()
        client.close()
    local = policy.reference(
        0.03,
        obs,
        env.task.instruction,
        history,
        reference_noise(100000, 2, (policy.horizon, policy.action_dim)),
    )
    for name in ("chunk", "state_pos", "state_rot"):
        assert torch.equal(getattr(reply.reference, name), getattr(local, name))
    assert all(
        torch.equal(getattr(reply.reference.context, k), getattr(local.context, k))
        for k in ("tokens", "mask")
    )


@pytest.mark.slow
def test_a_short_real_time_run_of_real_networks_on_the_simulated_robot(tmp_path):
    cell = SimulatedCell("usb_insertion", "default", 100000, 32, False, AgentConfig(), 0.001, 0.005)
    deployed = run_realtime(
        smoke_policy, SimulatedRobot(cell), realtime_section(), settings(), 100000, seconds=2.0
    )
    summary, trace = deployed.result.summary(), deployed.result.trace
    assert (
        summary["ticks"] == 200
        and summary["stopped_by"] is None
        and summary["reference_updates"] >= 3
    )
    assert summary["student_queries"] > 50 and (trace["source"] == SOURCES.index("student")).any()
    assert np.isfinite(trace["true_wrench"]).all() and deployed.outcome["duration_s"] > 1.5
    assert deployed.robot_status["fault"] is None


# --- configuration --------------------------------------------------------------------------------


def test_the_realtime_section_is_validated():
    with pytest.raises(ConfigError, match="realtime.tick_phase_ms < realtime.command_deadline_ms"):
        compose([], ["realtime.command_deadline_ms=12"])
    with pytest.raises(ConfigError, match="teacher_timeout_s must exceed"):
        compose([], ["realtime.reference_delay_s=3.0"])
    with pytest.raises(ConfigError, match="realtime.watchdog_missed_ticks=0 is invalid"):
        compose([], ["realtime.watchdog_missed_ticks=0"])
    s = LoopSettings.from_run_config(
        compose([], ["realtime.command_deadline_ms=4", "deploy.student_hz=50"])
    )
    assert (
        s.command_deadline_s == 0.004
        and s.agent.student_every == 2
        and math.isclose(s.period, 0.01)
    )


def test_the_command_refuses_bad_input_in_one_line(tmp_path, capsys):
    from fdl.cli import main

    base = ["deploy", "realtime", "smoke", f"run.root={tmp_path}", f"data.root={tmp_path}"]
    assert (
        main(base + ["--seconds", "0"]) == 2 and "--seconds must be > 0" in capsys.readouterr().err
    )
    assert (
        main(base + ["--method", "rtc"]) == 2 and "deploy another method" in capsys.readouterr().err
    )
    assert main(base) == 2 and "train it with `fdl train" in capsys.readouterr().err
    assert (
        main(base + ["realtime.tick_phase_ms=6"]) == 2
        and "tick_phase_ms <" in capsys.readouterr().err
    )


def test_a_remote_server_serves_runs_over_tcp_and_outlives_them(started):
    with socket.socket() as probe:  # a free port
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    from fdl.runtime.teacher_server import serve

    server = processes.start_child(
        serve, (FakePolicy, f"tcp://127.0.0.1:{port}", 0.0, 1, False), "remote-teacher"
    )
    try:
        deployed = run_realtime(
            FakePolicy,
            FakeRobot(),
            realtime_section(teacher_endpoint=f"tcp://127.0.0.1:{port}"),
            settings(),
            seed=0,
            seconds=1.0,
        )
        assert (
            deployed.result.stopped_by is None
            and deployed.result.summary()["reference_updates"] >= 5
        )
        assert server.is_alive()  # a client's close does not end a server it does not own
    finally:
        processes.end_child(server, timeout_s=0.0)
