"""The exported student (fdl.deploy.onnx_student): `fdl export student` on a stage-3 run directory,
onnxruntime against torch on the inputs of a simulated episode, the refusals, and
deploy.student_backend reaching the policy.

One export (several seconds) is shared by the module's tests; the other student
variants are `slow`."""

import json
import shutil
import sys

import pytest
import torch
from omegaconf import DictConfig, OmegaConf
from untrained import rollout, untrained_networks

from fdl import runs
from fdl.cli import main
from fdl.config import ConfigError, compose
from fdl.deploy.onnx_student import EXPORT_TOLERANCE, OnnxStudent, export_student
from fdl.deploy.policy import build_policy
from fdl.digests import DigestError, digest_path, verify
from fdl.evaluate.specs import policy_spec
from fdl.models.correction_student import CorrectionStudent, random_inputs
from fdl.models.prefix import Prefix
from fdl.models.student_inference import FusedStudent

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _save_runs(root) -> DictConfig:
    """Finished smoke runs of usb_insertion under `root` with untrained weights: a stage-2 teacher
    and a stage-3 student (checkpoints as the stages write them, config.yaml, metrics.json);
    returns their config."""
    cfg = compose(["smoke"], [f"run.root={root}"])
    teacher, student = untrained_networks(cfg)
    student_ckpt = {"hyper_parameters": dict(student.hparams), "state_dict": student.state_dict()}
    student.on_save_checkpoint(student_ckpt)
    teacher_ckpt = {
        "teacher_spec": teacher.spec(),
        "fdl_stage": 2,
        "state_dict": {f"teacher.{k}": v for k, v in teacher.state_dict().items()},
    }
    for stage, ckpt in (("stage2", teacher_ckpt), ("stage3", student_ckpt)):
        path = runs.checkpoint(cfg, stage)
        path.parent.mkdir(parents=True)
        torch.save(ckpt, path)
        OmegaConf.save(cfg, runs.run_dir(cfg, stage) / "config.yaml")
        runs.write_json_atomic(runs.run_dir(cfg, stage) / "metrics.json", {"stage": stage})
    return cfg


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(config of the runs, path of the stage-3 student exported by `fdl export student`)."""
    root = tmp_path_factory.mktemp("runs")
    cfg = _save_runs(root)
    path = root / "exported" / "student.onnx"
    assert main(["export", "student", str(runs.run_dir(cfg, "stage3")), "--onnx", str(path)]) == 0
    return cfg, path


def _onnx_config(cfg, path):
    return compose(
        ["smoke"],
        [f"run.root={cfg.run.root}", "deploy.student_backend=onnx", f"deploy.student_onnx={path}"],
    )


def test_onnxruntime_matches_torch_on_the_inputs_of_a_simulated_episode(exported):
    cfg, path = exported
    spec = policy_spec(_onnx_config(*exported), "full")
    assert spec.student_onnx == str(path)
    policy = build_policy(spec)  # deploy.student_backend=onnx reaches the policy
    assert isinstance(policy.student_inference, OnnxStudent)
    # the default: torch
    assert isinstance(build_policy(policy_spec(cfg, "full")).student_inference, FusedStudent)
    assert policy_spec(_onnx_config(*exported), "reference_only").student_onnx is None  # no student

    calls = []
    onnx_student = policy.student_inference

    def recorded(*args):
        out = onnx_student(*args)
        calls.append((args, out))
        return out

    policy.student_inference = recorded
    # 0.5 s of usb_insertion: every student query on a real observation and wrench history
    result = rollout(policy)
    assert result.student_queries == len(calls) > 20
    fused = policy.student.student.compile_inference()
    largest = 0.0
    for args, out in calls:
        for a, b in zip(out, fused(*args), strict=True):
            assert a.dtype == b.dtype == torch.float32 and a.shape == b.shape
            torch.testing.assert_close(a, b, rtol=0, atol=EXPORT_TOLERANCE)
            largest = max(largest, float(b.abs().max()))
    assert largest > 0.1  # corrections of a size at which the tolerance means something
    # the episode's wrench reached the student
    assert torch.cat([args[1] for args, _ in calls]).abs().max() > 0

    # a batch of those inputs in one call: every row within the tolerance of its own call
    batch = [Prefix.cat([args[0] for args, _ in calls[:5]])] + [
        torch.cat([args[i] for args, _ in calls[:5]]) for i in range(1, 6)
    ]
    alone = [torch.cat([out[j] for _, out in calls[:5]]) for j in range(2)]
    for a, b in zip(onnx_student(*batch), alone, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=EXPORT_TOLERANCE)


def test_the_file_records_what_a_runtime_checks_and_refuses_other_students_and_inputs(exported):
    cfg, path = exported
    student = OnnxStudent(path)
    meta = student.metadata
    assert (
        meta["opset"] == 18
        and meta["run"] == runs.run_name(cfg, "stage3")
        and meta["checkpoint"] == "last"
    )
    assert meta["inputs"]["context"] == {
        "dtype": "float32",
        "shape": ["batch", 24, 32],
    }  # 2 cameras x 4 + 16 tokens
    assert meta["inputs"]["force"]["shape"] == ["batch", 11, 6] and meta["outputs"]["d_delay"][
        "shape"
    ] == ["batch", 5, 9]
    assert meta["max_abs_diff"] <= EXPORT_TOLERANCE
    assert not list(path.parent.glob(".*"))  # no temporary file left beside it
    assert verify(path, "")  # written with its digest
    changed = path.parent / "changed" / path.name
    changed.parent.mkdir(exist_ok=True)
    data = bytearray(path.read_bytes())
    data[-64:-48] = bytes(16)  # 16 bytes of the file altered
    changed.write_bytes(bytes(data))
    shutil.copy(digest_path(path), digest_path(changed))
    with pytest.raises(
        DigestError, match=rf"^{changed} is not the file that was written.*export it again"
    ):
        OnnxStudent(changed)

    _, other = untrained_networks(cfg, seed=1)
    with pytest.raises(ValueError, match="exported from another student"):
        student.check_matches(other.student, "other.ckpt")
    with pytest.raises(FileNotFoundError, match="fdl export student"):
        OnnxStudent(path.parent / "missing.onnx")
    x = random_inputs(
        other.student, 2, n_context=24, history=11, generator=torch.Generator().manual_seed(0)
    )
    student(**x)
    with pytest.raises(ValueError, match="prefix tokens"):
        student(**dict(x, context=Prefix(x["context"].tokens[:, :20], x["context"].mask[:, :20])))
    with pytest.raises(ValueError, match="NaN"):
        student(
            **dict(
                x,
                force=torch.full_like(x["force"], float("nan")),
                force_mask=torch.ones_like(x["force_mask"]),
            )
        )
    with pytest.raises(ValueError, match="float32"):
        student(**dict(x, state=x["state"].double()))
    with pytest.raises(ValueError, match="at least one valid"):
        student(**dict(x, context=Prefix(x["context"].tokens, torch.zeros_like(x["context"].mask))))


def test_the_export_refuses_what_is_not_a_finished_stage3_run(exported, tmp_path, capsys):
    cfg, _ = exported
    unfinished = tmp_path / "unfinished"
    shutil.copytree(runs.run_dir(cfg, "stage3"), unfinished)
    (unfinished / "metrics.json").unlink()
    for run_dir, message in (
        (tmp_path / "missing", "is not a directory"),
        (tmp_path, "is not a run directory"),
        (runs.run_dir(cfg, "stage2"), "is a stage-2 run"),
        (unfinished, "is not finished"),
    ):
        out = tmp_path / "student.onnx"
        assert main(["export", "student", str(run_dir), "--onnx", str(out)]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and not out.exists()


def test_without_the_extra_the_command_names_the_install(exported, tmp_path, monkeypatch, capsys):
    cfg, _ = exported
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # as if not installed
    assert (
        main(
            [
                "export",
                "student",
                str(runs.run_dir(cfg, "stage3")),
                "--onnx",
                str(tmp_path / "s.onnx"),
            ]
        )
        == 2
    )
    assert "pip install -e '.[onnx]'" in capsys.readouterr().err


def test_the_backend_keys_are_validated_together():
    with pytest.raises(ConfigError, match="needs deploy.student_onnx"):
        compose(["smoke"], ["deploy.student_backend=onnx"])
    with pytest.raises(ConfigError, match="read only with deploy.student_backend=onnx"):
        compose(["smoke"], ["deploy.student_onnx=student.onnx"])
    with pytest.raises(ConfigError, match="student_backend"):
        compose(["smoke"], ["deploy.student_backend=tensorrt", "deploy.student_onnx=student.onnx"])


@pytest.mark.slow
@pytest.mark.parametrize(("heads", "n_arms"), [("single", 1), ("separate", 2)])
def test_every_student_variant_exports(tmp_path, heads, n_arms):
    torch.manual_seed(0)
    student = CorrectionStudent(
        {"d_model": 32, "n_heads": 2, "n_layers": 1, "tcn_channels": 16, "heads": heads},
        n_arms=n_arms,
        d_prefix=32,
    ).eval()
    meta = export_student(student, tmp_path / "s.onnx", n_context=12, history=11)
    assert json.loads(json.dumps(meta))["student"] == student.spec()
    onnx_student = OnnxStudent(tmp_path / "s.onnx")
    onnx_student.check_matches(student, "here")
    x = random_inputs(
        student, 3, n_context=12, history=11, generator=torch.Generator().manual_seed(2)
    )
    for a, b in zip(onnx_student(**x), student.compile_inference()(**x), strict=True):
        assert a.shape == (3, 5, 9 * n_arms)
        torch.testing.assert_close(a, b, rtol=0, atol=EXPORT_TOLERANCE)
    if heads == "single":
        assert torch.equal(onnx_student(**x)[1], torch.zeros(3, 5, 9))
