"""The methods table (fdl.methods, docs/architecture.md sec. 6) agrees with the overlays
and the executor."""

import subprocess
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from fdl.config import compose, config_dir
from fdl.deploy.executor import ExecutorConfig
from fdl.evaluate.specs import method_config
from fdl.methods import METHODS, NAMES, Method, method, package

ROOT = Path(__file__).resolve().parents[1]


def test_every_overlay_belongs_to_a_method_and_names_it():
    overlays = {
        f"{p.parent.name}/{p.stem}"
        for folder in ("ablations", "baselines")
        for p in (config_dir() / folder).glob("*.yaml")
    }
    assert overlays == {m.overlay for m in METHODS.values() if m.overlay}
    cfg = compose(["smoke"])
    for m in METHODS.values():
        mcfg = method_config(cfg, m.name)
        assert mcfg.run.variant == (m.name if m.overlay else "full")
        if m.deploys != "stage1":  # the teacher's mode is the one its targets were extracted with
            assert m.reference_mode == mcfg.targets.reference, m.name


def test_the_executor_flags_and_inputs_of_every_method_are_consistent():
    for m in METHODS.values():
        config = ExecutorConfig(**m.executor)
        assert config.uses_student == (m.deploys == "stage3"), m.name
        assert config.direct_chunks == (m.deploys == "stage1"), m.name
        assert m.student_input == "measured" or config.uses_student, m.name
        if (
            m.reference_mode == "conditioned" and not config.direct_chunks
        ):  # a conditioned chunk that is corrected:
            # only by a head blind to the wrench
            overlay = OmegaConf.load(ROOT / "configs" / f"{m.overlay}.yaml")
            assert (
                overlay.student.force_input is False and overlay.targets.reference == "conditioned"
            ), m.name
        elif not config.direct_chunks:
            assert m.reference_mode in ("agnostic", "zero_wrench"), m.name


def test_rows_are_validated_and_unknown_names_are_errors():
    # the paper's row order
    assert NAMES[:9] == (
        "no_force_vla",
        "forcevla",
        "ta_vla",
        "implicit_rdp",
        "temporal_teacher",
        "rtc",
        "rtc_trained",
        "a2c2",
        "full",
    )
    with pytest.raises(KeyError, match="unknown method 'fulll'"):
        method("fulll")
    with pytest.raises(ValueError, match="student_input"):
        Method("x", "execution", "X", "execution", "stage3", student_input="random")
    with pytest.raises(ValueError, match="needs an overlay"):
        Method("x", "retrain", "X", "supervision", "stage3")
    with pytest.raises(ValueError, match="the methods of a package execute their chunks directly"):
        Method("x", "baseline", "X", "main", "stage1", package="rtc")
    with pytest.raises(ValueError, match="package"):
        Method("x", "baseline", "X", "main", "stage1", {"direct_chunks": True}, package="ddim")
    with pytest.raises(KeyError, match="no method package 'ddim'"):
        package("ddim")
    with pytest.raises(ValueError, match="unknown executor flags"):
        Method("x", "execution", "X", "execution", "stage3", executor={"clip_rotation_deg": 1.0})


def test_an_execution_only_method_is_named_in_the_table_and_at_most_one_other_module():
    execution = [m.name for m in METHODS.values() if m.kind == "execution"]
    for name in execution:
        files = subprocess.run(
            ["git", "grep", "-l", "-w", name, "--", "fdl/*.py"],
            cwd=ROOT,
            capture_output=True,
            text=True,
        ).stdout.split()
        assert "fdl/methods/__init__.py" in files and len(files) <= 2, (name, files)
