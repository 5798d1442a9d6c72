"""The runtime's child processes (the teacher server, the simulated robot): started,
watched, always ended.

    process = start_child(target, args, name)
        # in it Ctrl-C is ignored: the parent ends its children
    exited(process) -> bool              # without reaping it, safe from any thread (the watchdog's)
    end_child(process)                     # join, then terminate, then kill: nothing is left behind
    parent_alive() -> bool         # in a child: False once the parent is gone (it then ends itself)
    with interrupt_on_sigterm(): ...    # SIGTERM raises KeyboardInterrupt like Ctrl-C (main thread)
    with realtime_priority(80): ...        # this thread (and threads it starts) under SCHED_FIFO 80
    context = zmq_context(80)          # a zmq context whose I/O threads run so too (None: normally)

Ctrl-C sends SIGINT to the whole foreground process group, children included. They ignore it, so the
parent's shutdown (stop the robot, close the sockets, end every child) runs in its order; a child
whose parent was killed notices (parent_alive) and ends itself.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
from collections.abc import Callable, Iterator
from multiprocessing.connection import wait

import zmq

# Children are forked from a fork server (started once per process, with the runtime's modules
# imported): each starts in a fraction of a second instead of importing torch, MuJoCo and the models
# again, and still starts clean (the server itself has no threads, GL contexts or sockets; renderers
# are created inside the child).
_CONTEXT = multiprocessing.get_context("forkserver")
_CONTEXT.set_forkserver_preload(["fdl.runtime.teacher_server", "fdl.runtime.simulated"])


def _child(target: Callable, args: tuple) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    target(*args)


def start_child(target: Callable, args: tuple, name: str) -> multiprocessing.Process:
    """A (daemonic) process running target(*args) with SIGINT ignored."""
    process = _CONTEXT.Process(target=_child, args=(target, args), name=name, daemon=True)
    process.start()
    return process


def exited(process: multiprocessing.Process) -> bool:
    """Whether the process has ended (its sentinel is ready); does not reap it."""
    return bool(wait([process.sentinel], timeout=0))


def end_child(process: multiprocessing.Process, timeout_s: float = 5.0) -> None:
    """Wait up to timeout_s for the process to end by itself, then terminate it, then kill it;
    reaped on return."""
    process.join(timeout_s)
    if process.is_alive():
        process.terminate()
        process.join(2.0)
    if process.is_alive():
        process.kill()
        process.join()


def parent_alive() -> bool:
    """In a child: whether the parent still runs (True in a process that is no
    child of the runtime)."""
    parent = multiprocessing.parent_process()
    return parent is None or parent.is_alive()


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


@contextlib.contextmanager
def interrupt_on_sigterm() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt inside the block (the previous handler is
    restored after it)."""
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def realtime_priority(
    priority: int | None, key: str = "realtime.control_priority"
) -> Iterator[None]:
    """Run the block in this thread under SCHED_FIFO at `priority` (1-99; None: unchanged); threads
    started inside it inherit it, and the thread's previous scheduling is restored after it. Needs
    CAP_SYS_NICE or an rtprio limit."""
    if priority is None:
        yield
        return
    previous = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except PermissionError:
        raise ValueError(
            f"{key}={priority}: this user may not schedule in real time (SCHED_FIFO needs "
            "CAP_SYS_NICE or an rtprio limit, e.g. '@realtime - rtprio 99' in "
            f"/etc/security/limits.conf); set {key}=null for the normal scheduler"
        ) from None
    try:
        yield
    finally:
        os.sched_setscheduler(0, *previous)


def zmq_context(priority: int | None) -> zmq.Context:
    """A zmq context whose I/O threads run under SCHED_FIFO at `priority` (None: the normal
    scheduler): the messages of a loop scheduled so are then not held up behind other work in the
    threads that carry them."""
    context = zmq.Context()
    if priority is not None:
        context.set(zmq.THREAD_SCHED_POLICY, os.SCHED_FIFO)
        context.set(zmq.THREAD_PRIORITY, int(priority))
    return context
