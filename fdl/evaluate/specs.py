"""From a method name to what deployment executes: its run config, its
checkpoints and its PolicySpec.

    mcfg = method_config(cfg, "single_head")  # the base config + configs/ablations/single_head.yaml
    spec = policy_spec(cfg, "single_head")
        # checkpoints of mcfg's finished runs + the table's settings

Everything a method is comes from its row of fdl.methods: its overlay, the stage it deploys, its
executor flags, its student input and its teacher's reference mode. The checkpoints are those of the
run directories of fdl.runs (deploy.checkpoint = last | best); the teacher of a student is the
stage fdl.training.upstream names (stage 2, or stage 1 where the method has no stage 2,
e.g. zero_wrench_query).
"""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from fdl import runs
from fdl.config import ConfigError, overlay_path
from fdl.data.datamodule import dataset_dir
from fdl.deploy.chunk_sampler import ChunkSampler
from fdl.deploy.executor import ExecutorConfig
from fdl.deploy.policy import PolicySpec
from fdl.methods import method, package
from fdl.training import upstream


def method_config(cfg: DictConfig, name: str) -> DictConfig:
    """The run config whose checkpoints a method uses: the base config plus the
    method's overlay, if any.

    `cfg` must describe the full model (run.variant = run.teacher = full): methods add their own
    overlay (fdl.methods: configs/ablations/<m>.yaml, configs/baselines/<m>.yaml), so evaluating
    several methods from one command line needs no per-method overlays.
    """
    row = method(name)
    if cfg.run.variant != "full" or cfg.run.teacher != "full":
        raise ConfigError(
            "fdl eval composes each method's overlay itself: pass the base config "
            f"(run.variant=full, run.teacher=full), not run.variant={cfg.run.variant} "
            f"run.teacher={cfg.run.teacher} (drop the ablation/baseline overlay and list the "
            "method in --methods)"
        )
    if row.overlay is None:
        return cfg
    merged = OmegaConf.merge(cfg, OmegaConf.load(overlay_path(row.overlay)))
    if merged.run.variant != name:
        raise ConfigError(
            f"configs/{row.overlay}.yaml must set run.variant={name}, got {merged.run.variant}"
        )
    return merged


def policy_spec(cfg: DictConfig, name: str) -> PolicySpec:
    """Find a method's checkpoints (fdl.runs, deploy.checkpoint = last | best) and its
    execution settings."""
    row, mcfg = method(name), method_config(cfg, name)
    which = str(cfg.deploy.checkpoint)
    executor = ExecutorConfig.from_run_config(mcfg, **row.executor)
    teacher_stage = "stage1" if row.deploys == "stage1" else upstream("stage3", mcfg)
    teacher = runs.checkpoint(mcfg, teacher_stage, which)
    student = runs.checkpoint(mcfg, "stage3", which) if row.deploys == "stage3" else None
    for path, stage in ((teacher, row.deploys), (student, "stage3")):
        if path is not None and not path.is_file():
            raise FileNotFoundError(
                f"method {name!r} needs {path}, which does not exist: train it with `fdl train "
                f"{stage} ...` (fdl eval trains what is missing unless --no-train)"
            )
    return PolicySpec(
        method=name,
        teacher_ckpt=str(teacher),
        student_ckpt=None if student is None else str(student),
        reference_mode=row.reference_mode,
        executor=executor,
        cameras=tuple(cfg.data.cameras),
        image_size=int(cfg.data.image_size),
        history_s=float(cfg.data.force_history_s),
        control_hz=float(cfg.data.control_hz),
        student_input=row.student_input,
        wrench_bank=str(dataset_dir(cfg)) if row.student_input == "shuffled" else None,
        student_onnx=str(cfg.deploy.student_onnx)
        if student is not None and cfg.deploy.student_backend == "onnx"
        else None,
        sampler=chunk_sampler(cfg, name),
        oracle=applied_oracle(cfg, row),
    )


def applied_oracle(cfg: DictConfig, row) -> str | None:
    """deploy.oracle for the methods it applies to (a student correcting an agnostic
    reference), else None."""
    applies = (
        row.deploys == "stage3"
        and row.reference_mode == "agnostic"
        and row.executor.get("prediction", "corrections") == "corrections"
    )
    return None if cfg.deploy.oracle is None or not applies else str(cfg.deploy.oracle)


def chunk_sampler(cfg: DictConfig, name: str) -> ChunkSampler:
    """How the method's queries become chunks: its package's sampler (fdl.methods.package),
    else the plain one."""
    row = method(name)
    return ChunkSampler() if row.package is None else package(row.package).sampler(cfg)
