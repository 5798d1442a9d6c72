"""Evaluation trials as Ray tasks, on a cluster or a local Ray (`--backend ray [--address ADDR]`).

    with RayBackend(address=None, num_cpus=2) as backend:   # a local Ray, started when first needed
        results = run_jobs(jobs, batch=16, backend=backend)      # the local backend's TrialResults

Units. The jobs are cut as the local backend cuts them (fdl.evaluate.rollouts): with batch = 1 one
trial per task, else one lockstep group of batch_groups(jobs, batch) per task: the groups of the
local backend, so on workers of the same machine kind and lock the results are the local backend's
for the same seeds and batch width. Each task takes one CPU and runs on one torch thread; the
results stream back as the tasks finish (ray.wait).

Weights travel by path, on a shared filesystem. A task carries the trials' PolicySpec (checkpoint
paths, the exported student's file where deploy.student_onnx names one; for the shuffled-input
control the dataset directory of its wrench bank) and the worker loads the networks itself, once per
worker process (rollouts' policy cache; Ray reuses its workers), as the local workers do. Every node
must therefore see run.root, and data.root where the shuffled control is evaluated, at the same
path; a task on a node that does not is a one-line error naming the node. Why not the object store:
training writes the runs there and the driver checks them there (same-config rule) before anything
runs, a policy needs several files (teacher, student, a whole demonstration dataset for the wrench
bank) that a worker reads once and reuses for every later task, and a shared run.root is what fdl's
other multi-machine work (Lightning's nodes, the sweep's workers) already needs. Workers write
nothing: traces and videos come back in the results and the driver writes every output.

Environment. Workers get MUJOCO_GL (this process's, else egl) and one thread per math library
(runtime_env env_vars); the code they import must be the driver's (every node has fdl installed at
the same commit). A local Ray is started with address="local" (never another user's instance on the
same machine), num_cpus CPUs, no dashboard and a small object store (results are small; larger ones
spill to disk) when the first jobs arrive, so a command that finds nothing to evaluate starts none,
and shut down on exit. A cluster address is connected to at once: a wrong one fails before training.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path

from fdl.deploy.policy import PolicySpec
from fdl.evaluate.metrics import TrialResult
from fdl.evaluate.rollouts import TrialJob, batch_groups, run_batch_one_thread, run_trial_one_thread

INSTALL_HINT = "pip install -e '.[ray]'"
LOCAL_OBJECT_STORE_BYTES = 256 * 1024**2
WORKER_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def import_ray():
    """The ray module; a ValueError (a clear one-line error) naming the install command where it
    cannot be imported."""
    try:
        import ray
    except ImportError as err:
        raise ValueError(
            f"--backend ray needs Ray, which cannot be imported ({err}): {INSTALL_HINT}"
        ) from None
    return ray


def _no_cluster(address: str, why) -> ValueError:
    return ValueError(
        f"no Ray cluster at --address {address} ({why}): start one with `ray start --head`, or "
        "leave --address out for a local Ray"
    )


def _check_reachable(address: str) -> None:
    """Raise _no_cluster unless a host:port address accepts a connection: ray.init retries an
    unreachable address without end (and without heeding Ctrl-C). Other forms ("auto",
    "ray://...") are left to Ray."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "://" in address:
        return
    try:
        socket.create_connection((host, int(port)), timeout=10).close()
    except OSError as err:
        raise _no_cluster(address, err) from None


def _needed_paths(spec: PolicySpec) -> list[str]:
    return [
        p
        for p in (spec.teacher_ckpt, spec.student_ckpt, spec.student_onnx, spec.wrench_bank)
        if p is not None
    ]


def _run_unit(batch: int, jobs: list[TrialJob]) -> list[tuple[int, TrialResult]]:
    """A task: the trials of one unit, (index within the unit, result); first checks that this
    node sees the runs."""
    missing = [
        p
        for p in dict.fromkeys(p for job in jobs for p in _needed_paths(job.spec))
        if not Path(p).exists()
    ]
    if missing:
        raise FileNotFoundError(
            f"{missing[0]} is not on Ray node {socket.gethostname()}: every node must see "
            "run.root (and data.root) at the same path, a shared filesystem"
        )
    if batch == 1:
        return [(0, run_trial_one_thread(jobs[0]))]
    return run_batch_one_thread((jobs, batch))


class RayBackend:
    """Trials as Ray tasks (fdl.evaluate.rollouts.Backend); a context manager that
    shuts Ray down on exit.

    address: a running cluster (`ray start --head` prints it; "auto": the one on this machine),
    None: a local Ray of num_cpus CPUs started here when the first jobs arrive.
    """

    def __init__(self, address: str | None = None, num_cpus: int = 1):
        if num_cpus < 1:
            raise ValueError(f"a local Ray needs num_cpus >= 1, got {num_cpus}")
        self._ray = import_ray()
        self.address, self.num_cpus = address, int(num_cpus)
        self._task = None  # the remote function, once connected

    def __enter__(self) -> RayBackend:
        if self.address is not None:
            self._connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _connect(self):
        """The ray module, connected (or a local Ray started) on first use."""
        ray = self._ray
        if self._task is not None:
            return ray
        runtime_env = {"env_vars": {**WORKER_ENV, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}}
        if self.address is None:
            ray.init(
                address="local",
                num_cpus=self.num_cpus,
                include_dashboard=False,
                object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                runtime_env=runtime_env,
                logging_level="WARNING",
            )
        else:
            _check_reachable(self.address)
            try:
                ray.init(address=self.address, runtime_env=runtime_env, logging_level="WARNING")
            except ConnectionError as err:  # "auto" with no cluster on this machine
                raise _no_cluster(self.address, err) from None
        self._task = ray.remote(num_cpus=1)(_run_unit)
        return ray

    @property
    def slots(self) -> int:
        """The cluster's CPUs: how many tasks run at once."""
        return max(1, int(self._connect().cluster_resources().get("CPU", 1)))

    def stream(self, jobs: list[TrialJob], batch: int) -> Iterator[tuple[int, TrialResult]]:
        """(job index, result) as the tasks finish; the tasks still queued are cancelled if the
        stream is closed."""
        if not jobs:
            return
        ray = self._connect()
        groups = [[i] for i in range(len(jobs))] if batch == 1 else batch_groups(jobs, batch)
        pending = {self._task.remote(batch, [jobs[i] for i in group]): group for group in groups}
        try:
            while pending:
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                group = pending.pop(ref)
                try:
                    finished = ray.get(ref)
                except ray.exceptions.RayTaskError as err:
                    if isinstance(
                        err.cause, (ValueError, FileNotFoundError)
                    ):  # bad input: its one line
                        raise err.cause from None
                    raise
                for j, result in finished:
                    yield group[j], result
        finally:
            for ref in pending:
                ray.cancel(ref)

    def close(self) -> None:
        """Shut the local Ray down (or disconnect from the cluster); a later
        stream connects again."""
        if self._task is not None:
            self._ray.shutdown()
            self._task = None
