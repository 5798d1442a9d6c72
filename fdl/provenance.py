"""Where a result came from: the machine, the libraries, the lock and the code of
the run that made it.

    env = environment(batch=16)     # {"cpu", "python", "packages", "lock", "git", "code", ...}
    portable(report, root)          # the report with every absolute path written relative to `root`

Every summary.json of an evaluation, a study or an ablation matrix holds `environment(...)` under
"environment": a result reproduces bit for bit only on the same kind of CPU (its vector kernels)
with the same lock and batch width, and statistically elsewhere (docs/reproducibility.md), so a
reader must be able to tell which it is. `lock.sha256` is the hash of the checkout's
requirements.lock and `lock.mismatches` the installed distributions whose versions differ from it
(empty when the venv is the lock's, as `make install` builds it); `git.dirty` says whether tracked
files other than the tables' outputs (OUTPUTS) differed from the commit. `code.sha256` is the
digest of the code a trial's result can depend on (code_digest): equal for two checkouts that
differ only in comments, docstrings, layout or the modules of NOT_RESULT_CODE, so a record's cell
stays current while that code does (fdl.paper).
"""

from __future__ import annotations

import ast
import hashlib
import os
import platform
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import torch

# the checkout (an editable install) holding requirements.lock
ROOT = Path(__file__).resolve().parents[1]
LOCK_FILE = "requirements.lock"
PACKAGES = ("torch", "mujoco", "numpy", "scipy", "lightning", "onnxruntime", "pyzmq")
# the modules that cannot change a trial: the command line, provenance, records, reports, tables,
# plots, figures, costs, kept traces, benchmarks, analyses, the wall-clock runtime and the table
# planner (paths relative to the checkout; a folder ends in /)
NOT_RESULT_CODE = (
    "fdl/cli.py",
    "fdl/provenance.py",
    "fdl/evaluate/records.py",
    "fdl/commands/",
    "fdl/bench/",
    "fdl/analysis/",
    "fdl/runtime/",
    "fdl/inspection.py",
    "fdl/paper.py",
    "fdl/evaluate/report.py",
    "fdl/evaluate/tables.py",
    "fdl/evaluate/plots.py",
    "fdl/evaluate/figures.py",
    "fdl/evaluate/costs.py",
    "fdl/evaluate/trace_record.py",
)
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


def version(name: str) -> str | None:
    """The installed version of distribution `name`, None where it is not installed."""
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
        installed = version(name)
        if installed != pinned:
            mismatches.append({"package": name, "lock": pinned, "installed": installed})
    return {"sha256": hashlib.sha256(text.encode()).hexdigest(), "mismatches": mismatches}


# what the table commands write into the checkout (the records and what the report makes of
# them): a change there is their output, never a change of what computed it, so it leaves a
# checkout clean (two table commands on one machine must not mark each other's records dirty)
OUTPUTS = ("results", "RESULTS.md", "BENCHMARKS.md", "figures")


def git(root: Path = ROOT) -> dict | None:
    """{"commit", "dirty"} of the checkout, None where it is no git checkout (or git is missing);
    dirty: a tracked file outside OUTPUTS differs from the commit."""

    def run(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()

    try:
        return {
            "commit": run("rev-parse", "HEAD"),
            "dirty": bool(
                run(
                    "status",
                    "--porcelain",
                    "--untracked-files=no",
                    "--",
                    ".",
                    *(f":(exclude){path}" for path in OUTPUTS),
                )
            ),
        }
    except (OSError, subprocess.SubprocessError):
        return None


def _without_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(body, list)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
    return tree


def code_digest(root: Path = ROOT) -> dict:
    """{"sha256", "modules"}: sha256 over every module of fdl/ and sim/ outside NOT_RESULT_CODE,
    each as its path and the dump of its syntax tree without docstrings (comments, docstrings and
    layout do not count)."""
    h, count = hashlib.sha256(), 0
    for path in sorted(p for package in ("fdl", "sim") for p in (root / package).rglob("*.py")):
        name = path.relative_to(root).as_posix()
        if any(name == x or (x.endswith("/") and name.startswith(x)) for x in NOT_RESULT_CODE):
            continue
        tree = _without_docstrings(ast.parse(path.read_text(), filename=name))
        h.update(f"{name}\n{ast.dump(tree)}\n".encode())
        count += 1
    return {"sha256": h.hexdigest(), "modules": count}


def environment(batch: int) -> dict:
    """What a result depends on besides its config and seeds (see the module doc); `batch`:
    its lockstep width."""
    return {
        "cpu": cpu(),
        "python": platform.python_version(),
        "platform": sys.platform,
        "packages": {name: version(name) for name in PACKAGES},
        "lock": lock(),
        "git": git(),
        "code": code_digest(),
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
