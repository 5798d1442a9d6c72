"""Where a result came from: the machine, the libraries, the lock and the code of
the run that made it.

    env = environment(batch=16)
        # {"cpu", "python", "platform", "packages", "lock", "git", "batch", "torch_threads"}
    portable(report, root)          # the report with every absolute path written relative to `root`

Every summary.json of an evaluation, a study or an ablation matrix holds `environment(...)` under
"environment": a result reproduces bit for bit only on the same kind of CPU (its vector kernels)
with the same lock and batch width, and statistically elsewhere (docs/reproducibility.md), so a
reader must be able to tell which it is. `lock.sha256` is the hash of the checkout's
requirements.lock and `lock.mismatches` the installed distributions whose versions differ from it
(empty when the venv is the lock's, as `make install` builds it); `git.dirty` says whether tracked
files differed from the commit.
"""

from __future__ import annotations

import hashlib
import os
import platform
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import torch

ROOT = (
    Path(__file__).resolve().parents[1]
)  # the checkout (an editable install) holding requirements.lock
LOCK_FILE = "requirements.lock"
PACKAGES = ("torch", "mujoco", "numpy", "scipy", "lightning", "onnxruntime", "pyzmq")
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)", re.MULTILINE)


def cpu() -> dict:
    """The CPU's model name, the vector kernels torch dispatches to and the variables
    that choose them."""
    model = platform.processor() or platform.machine()
    try:
        names = re.findall(
            r"^model name\s*:\s*(.+)$", Path("/proc/cpuinfo").read_text(), re.MULTILINE
        )
        model = names[0].strip() if names else model
    except OSError:
        pass
    chosen = {
        k: os.environ[k]
        for k in ("ATEN_CPU_CAPABILITY", "MKL_ENABLE_INSTRUCTIONS")
        if k in os.environ
    }
    return {
        "model": model,
        "machine": platform.machine(),
        "torch_capability": torch.backends.cpu.get_cpu_capability(),
        "logical_cpus": os.cpu_count(),
        "kernel_variables": chosen,
    }


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def lock(root: Path = ROOT) -> dict:
    """{"sha256": the lock file's hash or None without one, "mismatches": [{"package",
    "lock", "installed"}]}."""
    path = root / LOCK_FILE
    if not path.is_file():
        return {"sha256": None, "mismatches": []}
    text = path.read_text()
    mismatches = []
    for name, pinned in _PIN.findall(text):
        installed = _version(name)
        if installed != pinned:
            mismatches.append({"package": name, "lock": pinned, "installed": installed})
    return {"sha256": hashlib.sha256(text.encode()).hexdigest(), "mismatches": mismatches}


def git(root: Path = ROOT) -> dict | None:
    """{"commit", "dirty"} of the checkout, None where it is no git checkout (or git is missing)."""

    def run(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()

    try:
        return {
            "commit": run("rev-parse", "HEAD"),
            "dirty": bool(run("status", "--porcelain", "--untracked-files=no")),
        }
    except (OSError, subprocess.SubprocessError):
        return None


def environment(batch: int) -> dict:
    """What a result depends on besides its config and seeds (see the module doc); `batch`:
    its lockstep width."""
    return {
        "cpu": cpu(),
        "python": platform.python_version(),
        "platform": sys.platform,
        "packages": {name: _version(name) for name in PACKAGES},
        "lock": lock(),
        "git": git(),
        "batch": int(batch),
        "torch_threads": torch.get_num_threads(),
    }


def portable(obj, root: str | Path):
    """A copy of a JSON-like `obj` with every string that is an absolute path made relative to
    `root` (a path outside it becomes a relative path that climbs out), so a record names no
    directory of the machine it ran on."""
    base = os.path.abspath(root)
    if isinstance(obj, dict):
        return {k: portable(v, base) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [portable(v, base) for v in obj]
    if isinstance(obj, str) and os.path.isabs(obj):
        return os.path.relpath(obj, base)
    return obj
