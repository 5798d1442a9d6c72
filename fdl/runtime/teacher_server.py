"""The teacher as a policy server in a process of its own, over zmq (messages: fdl.runtime.wire).

    serve(build, "tcp://127.0.0.1:5555", delay_ms=190.0, device="cuda")  # build() -> a Policy
    serve(build, "tcp://0.0.0.0:5555", keys="keys/")   # another interface: CURVE, `fdl deploy keys`
    client = start_local_server(build, delay_ms, threads, timeout_s, fingerprint(policy), device)
    client = TeacherClient("tcp://gpu-host:5555", server_key="keys/teacher-server.key")  # remote
    client.wait_ready(timeout_s, fingerprint(policy))  # or (timeout_s): up, whatever it serves
    client.send(k, t, obs, instruction, history, seed)  # serial: the next once its reply arrived
    reply = client.poll()                  # non-blocking: a TeacherReply once the reference arrived
    client.close()                         # the run's own server is ended with it

A query is what fdl.deploy.loop gives Policy.reference: fields t (t_k, episode seconds),
instruction, seed (the trial's: the server draws eps_k = fdl.deploy.inputs.reference_noise(seed, k),
the simulated loop's noise), k and id; arrays tcp_pos (A, 3), tcp_rot (A, 3, 3), gripper (A,) (S_k),
image/<camera> (H, W, 3) uint8 and the wrench history (history_times, history_values, history_first:
fdl.deploy.inputs.WrenchHistory.snapshot), which the force-conditioned teachers of the direct
baselines read. The reply is the Reference (reference_arrays: the chunk, S_k and the pooled prefix
the student reads) with its id, the server's compute_ms (wall), cpu_ms and held_ms.

`device` places the teacher's networks (Policy.place_teacher: cuda on a GPU host); queries are
prepared and references returned on the host CPU.

Latency emulation: with delay_ms = X the server holds each reply until X ms after its query arrived
(when the forward pass took less), so a fast machine answers like the paper's 190 ms teacher;
measured on the server, it holds across a network. A failed query is answered with an error message,
never fatal to the server. The watchdog reads the client's `pending_since` (host clock) and
`exited()` from its own thread.

More: docs/realtime.md, "The teacher server".
"""

from __future__ import annotations

import hashlib
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import zmq

from fdl.deploy.inputs import reference_noise
from fdl.deploy.reference import Reference
from fdl.runtime import processes
from fdl.runtime.endpoints import loopback, secure_client, secure_server
from fdl.runtime.queries import HEADER_BYTES, QueryLimits, check_query, check_reply
from fdl.runtime.wire import Message, decode, encode, reference_arrays, reference_from

POLL_MS = 100  # how often an idle server looks at its parent
RECEIVE_QUEUE = 8  # messages queued per peer (zmq.RCVHWM); a client has one query out at a time


def fingerprint(policy) -> str:
    """A digest of what a reference depends on besides the query: the method, chunk
    shape and normalizer."""
    digest = hashlib.sha256(f"{policy.name}:{policy.horizon}:{policy.action_dim}".encode())
    for key, value in sorted(policy.normalizer.state_dict().items()):
        digest.update(key.encode())
        digest.update(value.detach().cpu().double().numpy().tobytes())
    return digest.hexdigest()[:16]


def _answer(
    policy, limits: QueryLimits, message: Message, delay_s: float, received: float
) -> list[bytes]:
    """The reply frames to one message."""
    if message.kind == "ping":
        return encode("ready", {"method": policy.name, "fingerprint": fingerprint(policy)})
    if message.kind != "query":
        raise ValueError(f"unknown message kind {message.kind!r}")
    check_query(message, limits)
    f, a = message.fields, message.arrays
    obs = {k: a[k] for k in ("tcp_pos", "tcp_rot", "gripper")}
    obs["images"] = {
        name.removeprefix("image/"): v for name, v in a.items() if name.startswith("image/")
    }
    history = policy.history()
    history.load(
        {"times": a["history_times"], "values": a["history_values"], "first": a["history_first"]}
    )
    eps = reference_noise(int(f["seed"]), int(f["k"]), (policy.horizon, policy.action_dim))
    cpu = time.process_time()
    reference = policy.reference(float(f["t"]), obs, str(f["instruction"]), history, eps)
    computed, cpu = time.perf_counter(), time.process_time() - cpu
    held = max(0.0, received + delay_s - computed)
    time.sleep(held)
    return encode(
        "reference",
        {
            "id": f["id"],
            "query_time": reference.query_time,
            "compute_ms": 1000.0 * (computed - received),
            "cpu_ms": 1000.0 * cpu,
            "held_ms": 1000.0 * held,
        },
        reference_arrays(reference),
    )


def _listening(
    context: zmq.Context, endpoint: str, keys: str | None, max_frame_bytes: int
) -> zmq.Socket:
    """A ROUTER socket bound to `endpoint` that drops frames over max_frame_bytes; a one-line
    ValueError where the endpoint cannot be bound or a non-loopback endpoint has no keys."""
    if keys is None and not loopback(endpoint):
        raise ValueError(
            f"{endpoint} is reachable from other machines: serve it encrypted, with the keys of "
            "`fdl deploy keys DIR` (--keys DIR), or bind loopback (tcp://127.0.0.1:PORT)"
        )
    socket = context.socket(zmq.ROUTER)
    socket.setsockopt(zmq.LINGER, 0)
    socket.setsockopt(zmq.MAXMSGSIZE, int(max_frame_bytes))
    socket.setsockopt(zmq.RCVHWM, RECEIVE_QUEUE)
    try:
        if keys is not None:
            secure_server(socket, keys)
        socket.bind(endpoint)
    except zmq.ZMQError as err:
        socket.close()
        raise ValueError(
            f"cannot bind {endpoint}: {err.strerror} (another server on that port? choose another "
            "--bind)"
        ) from None
    except BaseException:
        socket.close()
        raise
    return socket


def check_endpoint(endpoint: str, keys: str | None = None) -> None:
    """What `serve` checks before it builds the policy: the endpoint, the keys and that it can bind
    (a probe socket, closed again); a one-line ValueError or FileNotFoundError otherwise."""
    context = zmq.Context()
    try:
        _listening(context, endpoint, keys, HEADER_BYTES).close()
    finally:
        context.term()


def serve(
    build: Callable[[], object],
    endpoint: str,
    delay_ms: float = 0.0,
    threads: int = 1,
    closable: bool = False,
    device: str = "cpu",
    keys: str | None = None,
) -> None:
    """Answer queries on `endpoint` (bound: loopback, ipc, or any interface with CURVE `keys`, a
    directory of `fdl deploy keys`) with the Policy build() returns, its teacher on `device`, until
    a `close` message (closable servers only: a run's own) or, in a child process, until
    its parent is gone."""
    check_endpoint(endpoint, keys)
    torch.set_num_threads(int(threads))
    policy = build()
    policy.place_teacher(device)
    limits = QueryLimits.of(policy)
    context = zmq.Context()
    try:
        socket = _listening(context, endpoint, keys, limits.max_frame_bytes)
    except BaseException:
        context.term()
        raise
    try:
        while processes.parent_alive():
            if not socket.poll(POLL_MS):
                continue
            peer, *frames = socket.recv_multipart()
            received = time.perf_counter()
            query_id = None
            try:
                message = decode(frames)
                query_id = message.fields.get("id")
                if message.kind == "close":
                    if closable:
                        return
                    raise ValueError(
                        "this teacher server serves several runs: it is not closed by a client"
                    )
                reply = _answer(policy, limits, message, delay_ms / 1000.0, received)
            except Exception as err:  # noqa: BLE001 - a bad query is answered, the server keeps serving
                reply = encode("error", {"id": query_id, "message": f"{type(err).__name__}: {err}"})
            socket.send_multipart([peer, *reply])
    finally:
        socket.close()
        context.term()


@dataclass(frozen=True)
class TeacherReply:
    reference: Reference
    latency_s: float  # from the query's send to its reply's receipt, host clock (the client's poll)
    compute_ms: float  # the server's forward pass (wall time)
    cpu_ms: float  # the CPU time of the server's process during it (all its threads)
    held_ms: float  # the emulated delay on top of it


class TeacherClient:
    """The control process's end of a teacher server (see the module doc). Not thread-safe except
    for `pending_since` and `exited()`, which the watchdog reads."""

    def __init__(
        self, endpoint: str, process=None, cleanup: str | None = None, server_key: str | None = None
    ):
        self.endpoint, self.process, self._cleanup = endpoint, process, cleanup
        self._context = zmq.Context()
        self._socket = self._context.socket(zmq.DEALER)
        self._socket.setsockopt(zmq.LINGER, 0)
        try:
            # the endpoint checked, the server's key pinned
            secure_client(self._socket, endpoint, server_key)
            self._socket.connect(endpoint)
        except BaseException as err:
            self._socket.close()
            self._context.term()
            if isinstance(err, zmq.ZMQError):
                raise ValueError(f"cannot connect to {endpoint}: {err.strerror}") from None
            raise
        self._next_id, self._pending = 0, None  # (id, sent at, S_k sent)
        self.pending_since: float | None = None
        self.chunk_shape: tuple[int, int] | None = None  # what replies must hold (wait_ready)

    @property
    def busy(self) -> bool:
        """A query is out and its reply has not arrived."""
        return self._pending is not None

    def exited(self) -> bool:
        """Whether the run's own server process has ended (False for a remote server: the
        timeout covers it)."""
        return self.process is not None and processes.exited(self.process)

    def _receive(self) -> Message | None:
        message = decode(self._socket.recv_multipart(zmq.NOBLOCK)) if self._socket.poll(0) else None
        if message is not None and message.kind == "error":
            if self._pending is not None and message.fields.get("id") == self._pending[0]:
                self._pending = self.pending_since = None  # answered, with an error
            raise RuntimeError(
                f"the teacher server at {self.endpoint} failed: {message.fields.get('message')}"
            )
        return message

    def wait_ready(
        self,
        timeout_s: float,
        expected: str | None = None,
        chunk_shape: tuple[int, int] | None = None,
    ) -> str:
        """Block until the server has built its policy and answered; its fingerprint. With
        `expected`, refuse a server whose fingerprint differs; with `chunk_shape` (H, Da), refuse
        replies of another shape from then on."""
        self._socket.send_multipart(encode("ping"))
        deadline = time.perf_counter() + timeout_s
        while time.perf_counter() < deadline:
            if self.exited():
                raise RuntimeError(
                    f"the teacher server exited during start-up (exit code {self.process.exitcode})"
                )
            if (
                self._socket.poll(POLL_MS)
                and (message := self._receive()) is not None
                and message.kind == "ready"
            ):
                served = message.fields.get("fingerprint")
                if expected is not None and served != expected:
                    raise ValueError(
                        f"the teacher server at {self.endpoint} serves method "
                        f"{message.fields.get('method')!r} with other models (fingerprint "
                        f"{served}, this run's {expected}): start it with this run's config "
                        "and method"
                    )
                if chunk_shape is not None:
                    self.chunk_shape = (int(chunk_shape[0]), int(chunk_shape[1]))
                return str(served)
        raise TimeoutError(
            f"no teacher server answered at {self.endpoint} within {timeout_s:g} s "
            "(realtime.startup_timeout_s): start `fdl deploy teacher-server` there, with the keys "
            "this run pins if it is not loopback"
        )

    def send(self, k: int, t: float, obs: dict, instruction: str, history, seed: int) -> None:
        """Query k at episode time t (obs: tcp_pos, tcp_rot, gripper, images; history:
        a WrenchHistory)."""
        if self._pending is not None:
            raise RuntimeError("teacher queries are serial: the previous one has not been answered")
        snapshot = history.snapshot()
        arrays = {k_: np.asarray(obs[k_], np.float64) for k_ in ("tcp_pos", "tcp_rot", "gripper")}
        arrays |= {f"image/{name}": np.asarray(frame) for name, frame in obs["images"].items()}
        arrays |= {
            "history_times": snapshot["times"],
            "history_values": snapshot["values"],
            "history_first": snapshot["first"],
        }
        fields = {
            "id": self._next_id,
            "k": int(k),
            "t": float(t),
            "instruction": instruction,
            "seed": int(seed),
        }
        frames = encode("query", fields, arrays)
        now = time.perf_counter()
        self._socket.send_multipart(frames, zmq.NOBLOCK)
        self._pending, self.pending_since = (
            (self._next_id, now, arrays["tcp_pos"], arrays["tcp_rot"]),
            now,
        )
        self._next_id += 1

    def poll(self) -> TeacherReply | None:
        """The reply to the pending query if it has arrived (non-blocking); other
        messages are dropped."""
        while (message := self._receive()) is not None:
            if (
                message.kind == "reference"
                and self._pending is not None
                and message.fields.get("id") == self._pending[0]
            ):
                _, sent, pos, rot = self._pending
                latency = time.perf_counter() - sent
                self._pending = self.pending_since = None
                reference, fields = reference_from(message), message.fields
                if self.chunk_shape is not None:
                    check_reply(
                        reference.chunk,
                        reference.state_pos,
                        reference.state_rot,
                        *self.chunk_shape,
                        pos,
                        rot,
                    )
                return TeacherReply(
                    reference,
                    latency,
                    float(fields["compute_ms"]),
                    float(fields["cpu_ms"]),
                    float(fields["held_ms"]),
                )
        return None

    def close(self) -> None:
        """Close the connection; the run's own server is told to close, then ended
        (fdl.runtime.processes)."""
        if self.process is not None:
            try:
                self._socket.send_multipart(encode("close"), zmq.NOBLOCK)
            except zmq.ZMQError:
                pass
            processes.end_child(self.process)
        self._socket.close()
        self._context.term()
        if self._cleanup is not None:
            shutil.rmtree(self._cleanup, ignore_errors=True)


def start_local_server(
    build: Callable[[], object],
    delay_ms: float,
    threads: int,
    timeout_s: float,
    expected: str,
    device: str = "cpu",
    chunk_shape: tuple[int, int] | None = None,
) -> TeacherClient:
    """A teacher server process of this run's own (ipc socket in a fresh temporary directory),
    ready; its replies checked against `chunk_shape` (H, Da) when given."""
    folder = tempfile.mkdtemp(prefix="fdl-teacher-")
    endpoint = f"ipc://{folder}/teacher"
    process = processes.start_child(
        serve, (build, endpoint, delay_ms, threads, True, device), "fdl-teacher-server"
    )
    client = TeacherClient(endpoint, process, cleanup=folder)
    try:
        client.wait_ready(timeout_s, expected, chunk_shape)
    except BaseException:
        client.close()
        raise
    return client
