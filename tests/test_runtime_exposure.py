"""The teacher server facing a hostile or clumsy peer (fdl.runtime.endpoints, fdl.runtime.queries):
loopback by default, CURVE with a pinned key elsewhere, oversized frames dropped unread, every query
and reply checked, and start-up errors as one line before any model is built. Traffic only on
127.0.0.1 and ipc sockets."""

import functools
import os
import socket
import stat
import time

import numpy as np
import pytest
import zmq
from runtime_fakes import START_POS, FakePolicy, FakeRobot

from fdl.deploy.inputs import WrenchHistory
from fdl.runtime import processes
from fdl.runtime.endpoints import host_of, key_files, loopback, write_keys
from fdl.runtime.queries import QueryError, QueryLimits
from fdl.runtime.run import run_realtime
from fdl.runtime.teacher_server import (
    TeacherClient,
    check_endpoint,
    fingerprint,
    serve,
    start_local_server,
)
from fdl.runtime.wire import decode, encode


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def obs(**changes):
    base = {
        "tcp_pos": START_POS.copy(),
        "tcp_rot": np.eye(3)[None],
        "gripper": np.array([0.25]),
        "images": {"external": np.zeros((4, 4, 3), np.uint8)},
    }
    return base | changes


def history(times=None, values=None):
    h = WrenchHistory(0.1, 100.0, 1)
    for t, w in zip(
        times if times is not None else np.arange(12) / 100.0,
        values if values is not None else np.ones((12, 1, 6)),
        strict=True,
    ):
        h.append(t, w)
    return h


def answer(client, query_obs, query_history, timeout_s=60.0):
    """The reply to one query (raises what poll raises)."""
    client.send(1, 0.2, query_obs, "insert the usb plug", query_history, seed=7)
    deadline = time.perf_counter() + timeout_s
    while (reply := client.poll()) is None:
        assert time.perf_counter() < deadline, "no reply"
        time.sleep(0.002)
    return reply


class Recorder:
    """A build function that records whether it ran."""

    def __init__(self):
        self.calls = 0

    def __call__(self):
        self.calls += 1
        return FakePolicy()


# --- endpoints ------------------------------------------------------------------------------------


def test_endpoints_are_parsed_and_only_loopback_counts_as_local():
    assert (
        loopback("tcp://127.0.0.1:5555")
        and loopback("tcp://localhost:1")
        and loopback("tcp://[::1]:9")
    )
    assert loopback("ipc:///tmp/x/teacher")
    for exposed in (
        "tcp://*:5555",
        "tcp://0.0.0.0:5555",
        "tcp://192.0.2.7:5555",
        "tcp://eth0:5555",
    ):
        assert not loopback(exposed), exposed
    assert host_of("tcp://[::1]:80") == "::1"
    for bad in (
        "tcp://nohost",
        "tcp://127.0.0.1:0",
        "tcp://127.0.0.1:70000",
        "http://127.0.0.1:80",
        "ipc://",
    ):
        with pytest.raises(ValueError, match="tcp://"):
            host_of(bad)


def test_the_server_binds_loopback_by_default():
    from fdl.cli import build_parser

    args = build_parser().parse_args(["deploy", "teacher-server", "smoke"])
    assert args.bind == "tcp://127.0.0.1:5555" and args.keys is None


def test_an_exposed_bind_without_keys_a_bad_endpoint_and_a_port_in_use_fail_before_the_model_is_built():  # noqa: E501
    build = Recorder()
    for endpoint, match in (
        ("tcp://0.0.0.0:5555", "reachable from other machines"),
        ("tcp://*:5555", "reachable from other machines"),
        ("tcp://nohost", "needs a host"),
    ):
        with pytest.raises(ValueError, match=match):
            serve(build, endpoint)
    context = zmq.Context()
    taken = context.socket(zmq.ROUTER)
    taken.setsockopt(zmq.LINGER, 0)
    port = free_port()
    taken.bind(f"tcp://127.0.0.1:{port}")
    try:
        with pytest.raises(
            ValueError, match=rf"^cannot bind tcp://127.0.0.1:{port}: .*choose another --bind"
        ):
            serve(build, f"tcp://127.0.0.1:{port}")
    finally:
        taken.close()
        context.term()
    assert build.calls == 0
    check_endpoint(f"tcp://127.0.0.1:{port}")  # free again: the probe binds, then lets go


def test_the_command_says_an_exposed_bind_needs_keys_in_one_line(tmp_path, capsys):
    from fdl.cli import main

    base = ["deploy", "teacher-server", "smoke", f"run.root={tmp_path}", f"data.root={tmp_path}"]
    assert main(base + ["--bind", "tcp://0.0.0.0:5555"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "fdl deploy keys DIR" in err


def test_a_run_whose_remote_server_never_answers_ends_at_once_without_building(tmp_path):
    build = Recorder()
    section = {"teacher_endpoint": f"tcp://127.0.0.1:{free_port()}", "startup_timeout_s": 0.5}
    from test_runtime import realtime_section, settings

    with pytest.raises(TimeoutError, match="no teacher server answered"):
        run_realtime(
            build, FakeRobot(), realtime_section(**section), settings(), seed=0, seconds=1.0
        )
    assert build.calls == 0
    with pytest.raises(ValueError, match="realtime.teacher_server_key"):
        # off loopback: no client without a pinned key (nothing is sent)
        TeacherClient("tcp://192.0.2.7:5555")


# --- CURVE ----------------------------------------------------------------------------------------


def test_keys_are_written_once_with_a_private_secret(tmp_path, capsys):
    from fdl.cli import main

    assert main(["deploy", "keys", str(tmp_path / "keys")]) == 0
    public, secret = key_files(tmp_path / "keys")
    assert public.is_file() and stat.S_IMODE(os.stat(secret).st_mode) == 0o600
    assert "realtime.teacher_server_key=" in capsys.readouterr().out
    assert (
        main(["deploy", "keys", str(tmp_path / "keys")]) == 2
        and "exists" in capsys.readouterr().err
    )


def test_only_a_server_holding_the_pinned_key_can_serve_chunks(tmp_path):
    ours, impostor = tmp_path / "ours", tmp_path / "impostor"
    write_keys(ours)
    write_keys(impostor)
    port = free_port()
    endpoint = f"tcp://127.0.0.1:{port}"
    # an impostor serving the same models on the endpoint the client expects, with keys of its own
    server = processes.start_child(
        serve, (FakePolicy, endpoint, 0.0, 1, False, "cpu", str(impostor)), "impostor"
    )
    try:
        client = TeacherClient(endpoint, server_key=str(key_files(ours)[0]))
        try:
            with pytest.raises(TimeoutError, match="no teacher server answered"):
                client.wait_ready(3.0)  # the CURVE handshake fails: no message passes either way
        finally:
            client.close()
    finally:
        processes.end_child(server, timeout_s=0.0)
    server = processes.start_child(
        serve, (FakePolicy, endpoint, 0.0, 1, False, "cpu", str(ours)), "teacher"
    )
    try:
        client = TeacherClient(endpoint, server_key=str(key_files(ours)[0]))
        try:
            client.wait_ready(60.0, fingerprint(FakePolicy()), (20, 10))
            assert answer(client, obs(), history()).reference.chunk.shape == (20, 10)
        finally:
            client.close()
    finally:
        processes.end_child(server, timeout_s=0.0)


# --- what a server accepts ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def server():
    client = start_local_server(
        FakePolicy, 0.0, 1, 120.0, fingerprint(FakePolicy()), chunk_shape=(20, 10)
    )
    yield client
    client.close()


def vm_peak_kb(pid: int) -> int:
    status = open(f"/proc/{pid}/status").read()
    return int(status.split("VmHWM:")[1].split()[0])


def test_an_oversized_frame_is_dropped_before_the_server_allocates_it(server):
    limit = QueryLimits.of(FakePolicy()).max_frame_bytes
    before = vm_peak_kb(server.process.pid)
    context = zmq.Context()
    rogue = context.socket(zmq.DEALER)
    rogue.setsockopt(zmq.LINGER, 0)
    rogue.connect(server.endpoint)
    try:
        for _ in range(3):
            # 32 MB frames
            rogue.send_multipart(encode("query", {"t": 0.1}, {"x": np.zeros(4_000_000)}))
        assert not rogue.poll(1500)  # dropped: no answer, not even an error
    finally:
        rogue.close()
        context.term()
    # never held a 32 MB frame
    assert limit < 1_000_000 and vm_peak_kb(server.process.pid) - before < 16_000
    assert answer(server, obs(), history()).reference.query_time == 0.2  # and it still serves


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"obs": obs(tcp_pos=np.array([[np.nan, 0.0, 0.2]]))}, "tcp_pos holds NaN"),
        ({"obs": obs(tcp_pos=np.array([[1e3, 0.0, 0.2]]))}, "tcp_pos holds 1e\\+03, beyond"),
        ({"obs": obs(tcp_rot=np.diag([1.0, 1.0, -1.0])[None])}, "tcp_rot is not a rotation"),
        ({"obs": obs(tcp_rot=2 * np.eye(3)[None])}, "tcp_rot holds 2"),
        (
            {"obs": obs(images={"external": np.zeros((8, 8, 3), np.uint8)})},
            "image/external must be uint8 \\(4, 4, 3\\)",
        ),
        (
            {"obs": obs(images={"wrist": np.zeros((4, 4, 3), np.uint8)})},
            "the query.s images \\[.wrist.\\] are not the cameras",
        ),
        (
            {"history": history(times=np.r_[np.arange(11) / 100.0, np.nan])},
            "history_times holds NaN",
        ),
        (
            {"history": history(values=np.full((12, 1, 6), 1e308))},
            "history_values holds 1e\\+308, beyond",
        ),
    ],
)
def test_a_query_out_of_bounds_is_answered_with_one_line_naming_it(server, change, match):
    with pytest.raises(RuntimeError, match=f"failed: QueryError: {match}"):
        answer(server, change.get("obs", obs()), change.get("history", history()))
    assert answer(server, obs(), history()).reference.chunk.shape == (
        20,
        10,
    )  # the server keeps serving


def test_a_history_longer_than_the_policy_keeps_is_refused_unread(server):
    context = zmq.Context()
    peer = context.socket(zmq.DEALER)
    peer.setsockopt(zmq.LINGER, 0)
    peer.connect(server.endpoint)
    n = 1000  # a client's WrenchHistory keeps 19 samples; a crafted query carries more
    arrays = {
        "tcp_pos": START_POS,
        "tcp_rot": np.eye(3)[None],
        "gripper": np.array([0.25]),
        "image/external": np.zeros((4, 4, 3), np.uint8),
        "history_times": np.arange(n) / 100.0,
        "history_values": np.zeros((n, 1, 6)),
        "history_first": np.array(0.0),
    }
    try:
        peer.send_multipart(
            encode("query", {"id": 0, "k": 0, "t": 10.0, "instruction": "x", "seed": 1}, arrays)
        )
        assert peer.poll(30_000)
        reply = decode(peer.recv_multipart())
    finally:
        peer.close()
        context.term()
    assert (
        reply.kind == "error"
        and "the history holds 1000 samples; the policy keeps at most 19" in reply.fields["message"]
    )


# --- what a client accepts ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("corrupt", "match"),
    [("nan", "the served chunk holds NaN"), ("state", "relative to another state")],
)
def test_a_client_refuses_a_chunk_no_teacher_of_its_run_would_serve(corrupt, match):
    client = start_local_server(
        functools.partial(FakePolicy, corrupt=corrupt),
        0.0,
        1,
        120.0,
        fingerprint(FakePolicy()),
        chunk_shape=(20, 10),
    )
    try:
        with pytest.raises(QueryError, match=match):
            answer(client, obs(), history())
    finally:
        client.close()
