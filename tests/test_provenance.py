"""What a result records of where it came from (fdl.provenance)."""

import hashlib
import os
import subprocess

import numpy as np
import torch

from fdl import provenance


def test_the_environment_names_the_cpu_kernels_libraries_lock_and_batch():
    env = provenance.environment(batch=3)
    assert env["batch"] == 3 and env["torch_threads"] == torch.get_num_threads()
    assert (
        env["packages"]["torch"] == torch.__version__ and env["packages"]["numpy"] == np.__version__
    )
    assert (
        env["cpu"]["torch_capability"] == torch.backends.cpu.get_cpu_capability()
        and env["cpu"]["model"]
    )
    lock_file = provenance.ROOT / provenance.LOCK_FILE
    assert env["lock"]["sha256"] == hashlib.sha256(lock_file.read_bytes()).hexdigest()
    assert isinstance(env["lock"]["mismatches"], list)


def test_the_kernel_variables_are_recorded_where_set(monkeypatch):
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
    assert provenance.cpu()["kernel_variables"] == {"ATEN_CPU_CAPABILITY": "avx2"}


def test_installed_versions_that_differ_from_the_lock_are_listed(tmp_path):
    (tmp_path / provenance.LOCK_FILE).write_text(
        f"numpy=={np.__version__} \\\n    --hash=sha256:00\n"
        "torch==0.0.1 \\\n    --hash=sha256:00\n    # via fdl\n"
        "not-a-distribution-here==1.0 ; python_version >= '3'\n"
    )
    found = provenance.lock(tmp_path)
    assert found["mismatches"] == [
        {"package": "torch", "lock": "0.0.1", "installed": torch.__version__},
        {"package": "not-a-distribution-here", "lock": "1.0", "installed": None},
    ]
    assert provenance.lock(tmp_path / "nowhere") == {"sha256": None, "mismatches": []}


def test_a_directory_outside_any_checkout_has_no_commit(tmp_path):
    assert provenance.git(tmp_path) is None
    if (provenance.ROOT / ".git").exists():  # a clone (an unpacked release has no history to name)
        assert len(provenance.git()["commit"]) == 40


def test_portable_records_name_no_directory_of_the_machine(tmp_path):
    root = tmp_path / "runs"
    report = {
        "out": str(root / "eval" / "x"),
        "files": {"summary": str(root / "eval" / "x" / "summary.json")},
        "plots": [str(root / "a.png"), "relative/b.png"],
        "method": "full",
        "n": 3,
        "elsewhere": str(tmp_path / "other" / "c.npz"),
    }
    got = provenance.portable(report, root)
    assert got == {
        "out": os.path.join("eval", "x"),
        "files": {"summary": os.path.join("eval", "x", "summary.json")},
        "plots": ["a.png", "relative/b.png"],
        "method": "full",
        "n": 3,
        "elsewhere": os.path.join("..", "other", "c.npz"),
    }
    assert str(tmp_path) not in repr(got)


def test_a_checkout_is_dirty_by_its_code_not_by_the_records_written_into_it(tmp_path):
    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "cell.json").write_text("{}")
    (tmp_path / "RESULTS.md").write_text("tables")
    (tmp_path / "model.py").write_text("x = 1")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "first")
    assert provenance.git(tmp_path)["dirty"] is False
    (tmp_path / "results" / "cell.json").write_text('{"trials": []}')
    (tmp_path / "RESULTS.md").write_text("other tables")
    assert provenance.git(tmp_path)["dirty"] is False  # a table command's outputs
    (tmp_path / "model.py").write_text("x = 2")
    assert provenance.git(tmp_path)["dirty"] is True
