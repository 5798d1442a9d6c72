"""Stage 2: learn the force-agnostic mode phi = {z_nullF, W_in, W_out} with the stage-1
teacher theta frozen.

    module = AgnosticModule(cfg, teacher_ckpt="runs/.../stage1/last.ckpt")
    dm = DemoDataModule(cfg, normalizer_state=module.normalizer_state(), vocab=module.vocab)
    trainer.fit(module, dm)
    teacher = load_teacher("runs/.../stage2/last.ckpt")   # theta + phi, for stages 3 and deployment

The same flow-matching loss as stage 1 (paper Eq. 5-6), in mode "agnostic" (the wrench history is
not an input). theta has requires_grad False and the whole teacher stays in eval mode (dropout off)
even while phi trains; the optimizer sees phi only (stage2.* settings). The architecture, flow
settings, vocabulary and normalizer come from the stage-1 checkpoint; the adapter rank from this
run's adapter.rank. Logs train/flow_loss, val/flow_loss (agnostic), val/flow_loss_conditioned (the
frozen teacher on the same noise, a floor for the agnostic loss) and the agnostic mode's open-loop
errors. A stage-2 checkpoint holds the full teacher, so later stages load one file.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from lightning.fabric.utilities.warnings import PossibleUserWarning
from omegaconf import OmegaConf

from fdl import checkpoints
from fdl.methods import CORE_ARCHITECTURE, network_package
from fdl.models.flow import flow_loss
from fdl.models.temporal_teacher import TemporalTeacher
from fdl.stages.teacher import FlowModule, as_run_config


def _read_checkpoint(path, map_location="cpu") -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no teacher checkpoint at {path}")
    ckpt = checkpoints.load(path, map_location=map_location)
    if "teacher_spec" not in ckpt or "state_dict" not in ckpt:
        raise ValueError(
            f"{path} is not a stage-1/stage-2 teacher checkpoint (no teacher_spec/state_dict)"
        )
    return ckpt


def _teacher_state(ckpt: dict) -> dict[str, torch.Tensor]:
    return {
        k.removeprefix("teacher."): v
        for k, v in ckpt["state_dict"].items()
        if k.startswith("teacher.")
    }


def load_teacher(path, map_location="cpu", require_agnostic: bool = False) -> TemporalTeacher:
    """The TemporalTeacher (normalizer included) of a stage-1 or stage-2 checkpoint, frozen and in
    eval mode; for a stage-1 checkpoint of another model.architecture, that method's network
    (fdl.methods.network_package; it has no agnostic mode).

    `teacher.trained_stage` says which stage wrote it; a stage-1 teacher's agnostic mode is
    untrained, so pass require_agnostic=True where the agnostic mode will be used.
    """
    ckpt = _read_checkpoint(path, map_location)
    stage = int(ckpt.get("fdl_stage", 1))
    spec = ckpt["teacher_spec"]
    architecture = spec.get("model", {}).get("architecture", CORE_ARCHITECTURE)
    # a method's own stage-1 network, or None: the temporal teacher
    owner = network_package(architecture)
    if require_agnostic and owner is not None:
        raise ValueError(f"{path} holds a {architecture} network, which has no force-agnostic mode")
    if require_agnostic and stage < 2:
        raise ValueError(
            f"{path} is a stage-{stage} checkpoint: its force-agnostic mode is untrained; "
            "run stage 2"
        )
    teacher = (TemporalTeacher if owner is None else owner.Network)(**spec)
    teacher.load_state_dict(_teacher_state(ckpt))
    teacher.trained_stage = stage
    return teacher.eval().requires_grad_(False)


def _differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    keys = sorted(set(a) | set(b))
    out = []
    for k in keys:
        if isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
            out += _differences(a[k], b[k], f"{prefix}{k}.")
        elif a.get(k) != b.get(k):
            out.append(f"{prefix}{k}: {b.get(k)!r} (teacher) vs {a.get(k)!r} (this run)")
    return out


class AgnosticModule(FlowModule):
    """The stage-2 LightningModule. Give `teacher_ckpt` (a stage-1 checkpoint) to start a run;
    Lightning's load_from_checkpoint rebuilds from the stored `teacher_spec` and state dict (the
    stage-1 file is not needed)."""

    mode = "agnostic"
    stage = 2
    load_teacher = staticmethod(load_teacher)

    def __init__(self, cfg, teacher_ckpt: str | None = None, teacher_spec: dict | None = None):
        super().__init__()
        self.cfg = as_run_config(cfg)
        state, self.teacher_source = None, None
        if teacher_ckpt is not None:
            ckpt = _read_checkpoint(teacher_ckpt)
            teacher_spec, state = ckpt["teacher_spec"], _teacher_state(ckpt)
            self.teacher_source = str(teacher_ckpt)
            run = OmegaConf.to_container(self.cfg, resolve=True)
            diff = [
                d
                for key in ("model", "flow")
                for d in _differences(run[key], teacher_spec[key], f"{key}.")
            ]
            if diff:
                warnings.warn(
                    "stage 2 uses the stage-1 teacher's model/flow settings, which differ from "
                    "this run's: " + "; ".join(diff),
                    stacklevel=2,
                )
        elif teacher_spec is None:
            raise ValueError(
                "AgnosticModule needs teacher_ckpt (a stage-1 checkpoint) or teacher_spec"
            )
        spec = dict(teacher_spec, adapter=OmegaConf.to_container(self.cfg.adapter, resolve=True))
        self.save_hyperparameters(
            {"cfg": OmegaConf.to_container(self.cfg, resolve=True), "teacher_spec": spec}
        )
        self.teacher = TemporalTeacher(**spec)
        if state is not None:
            self._load_theta(state)
        self.teacher.requires_grad_(False)
        for p in self.teacher.phi_parameters():
            p.requires_grad_(True)
        self.teacher.eval()
        self._init_metrics()

    def _load_theta(self, state: dict[str, torch.Tensor]) -> None:
        """theta from the stage-1 state; phi keeps its fresh initialisation (W_out = 0)."""
        phi = {n for n, _ in self.teacher.phi_named_parameters()}
        theta_state = {k: v for k, v in state.items() if k not in phi}
        missing, unexpected = self.teacher.load_state_dict(theta_state, strict=False)
        lacking = sorted(set(missing) - phi)
        if lacking or unexpected:
            raise ValueError(
                f"the teacher checkpoint does not match the architecture: missing {lacking}, "
                f"unexpected {sorted(unexpected)}"
            )

    def train(self, mode: bool = True):
        """The frozen teacher stays in eval mode (dropout off) while phi trains."""
        super().train(mode)
        self.teacher.eval()
        return self

    def on_fit_start(self) -> None:
        # Lightning warns about modules in eval mode at the start of training; here that is the
        # point (frozen teacher). Silence that one warning until on_train_start, right after
        # Lightning has issued it.
        self._quiet = warnings.catch_warnings()
        self._quiet.__enter__()
        warnings.filterwarnings(
            "ignore", message=r"Found \d+ module\(s\) in eval mode", category=PossibleUserWarning
        )

    def on_train_start(self) -> None:
        quiet, self._quiet = getattr(self, "_quiet", None), None
        if quiet is not None:
            quiet.__exit__(None, None, None)
        super().on_train_start()

    def trainable_named_parameters(self) -> list:
        return self.teacher.phi_named_parameters()

    def extra_validation(self, batch, batch_idx, prefix) -> None:
        loss = flow_loss(
            self.teacher, batch, "conditioned", self._val_generator(batch_idx), prefix=prefix
        )
        self.log(
            "val/flow_loss_conditioned", loss, batch_size=batch["actions"].shape[0], sync_dist=True
        )

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        super().on_save_checkpoint(checkpoint)
        if self.teacher_source is not None:
            checkpoint["teacher_source"] = self.teacher_source
