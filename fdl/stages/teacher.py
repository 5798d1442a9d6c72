"""Stage 1: train the temporal force-conditioned flow-matching teacher T_theta (paper
Sec. III-A, Eq. 1-2).

    module = TeacherModule(cfg, vocab, n_arms, n_cameras,
        normalizer_state=datamodule.normalizer.state_dict())
    trainer.fit(module, datamodule)

Logs train/flow_loss and train/lr; val/flow_loss (seeded noise, comparable across validations) and,
on the first trainer.eval_batches validation batches, the open-loop error of sampled chunks (seeded
eps) against the demonstrated chunk in absolute coordinates: val/translation_error_mm,
val/rotation_error_deg (mean over valid steps) and the same at chunk steps 1, H/2 and H
(val/translation_error_mm_step{j}); with a TensorBoard logger also the whole per-step curve as a
figure. Checkpoints hold plain hyper-parameters and the teacher spec, so they load with
torch.load(weights_only=True); the teacher (normalizer included) is `module.teacher`.

A teacher with TA-VLA's torque head (model.torque_head) also learns its auxiliary output: the MSE of
the predicted normalized joint torques at the chunk's step times against the recorded ones (batch
future_force, valid steps), from the same forward pass as the flow loss, added with
model.torque_loss_weight; logged as train/torque_loss, val/torque_loss and train/loss (the sum that
is minimised). best.ckpt still minimises val/flow_loss.
"""

from __future__ import annotations

import copy
import functools
import math

import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf
from torchmetrics import Metric

from fdl.config.schema import Config, carry_renamed
from fdl.conventions.layout import to_absolute, unpack
from fdl.conventions.normalizer import Normalizer
from fdl.conventions.rotations import rotation_angle
from fdl.models.flow import flow_loss, flow_terms, masked_mse
from fdl.models.temporal_teacher import TemporalTeacher
from fdl.stages.recipe import random_shift


def as_run_config(cfg) -> DictConfig:
    """A full run config (DictConfig or the plain dict stored in a checkpoint, its renamed keys
    carried over: fdl.config.schema.RENAMED_KEYS) validated against the schema."""
    if not isinstance(cfg, DictConfig):
        cfg = carry_renamed(copy.deepcopy(dict(cfg)))
    return OmegaConf.merge(OmegaConf.structured(Config), cfg)


# --- optimisation -------------------------------------------------------------------------------
def warmup_cosine(step: int, warmup_steps: int, max_steps: int) -> float:
    """LR factor: linear warmup over warmup_steps to 1, then cosine decay to 0 at
    max_steps (0 afterwards)."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, max_steps - warmup_steps))
    return 0.5 * (1.0 + math.cos(math.pi * progress))


def adamw_warmup_cosine(named_parameters, optim_cfg) -> dict:
    """AdamW (no weight decay on biases, norms and other 1-D parameters) with a per-step
    warmup-cosine schedule."""
    params = [(n, p) for n, p in named_parameters if p.requires_grad]
    if not params:
        raise ValueError("no trainable parameters")
    groups = [
        {
            "params": [p for _, p in params if p.ndim >= 2],
            "weight_decay": float(optim_cfg.weight_decay),
        },
        {"params": [p for _, p in params if p.ndim < 2], "weight_decay": 0.0},
    ]
    optimizer = torch.optim.AdamW([g for g in groups if g["params"]], lr=float(optim_cfg.lr))
    schedule = functools.partial(
        warmup_cosine, warmup_steps=int(optim_cfg.warmup_steps), max_steps=int(optim_cfg.max_steps)
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
    return {
        "optimizer": optimizer,
        "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1},
    }


# --- open-loop action error ---------------------------------------------------------------------
def open_loop_errors(
    normalizer: Normalizer,
    n_arms: int,
    state: torch.Tensor,
    pred: torch.Tensor,
    target: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalized state (B, Ds) and relative chunks (B, H, Da) -> per-step translation error (B, H)
    in mm and rotation error (B, H) in degrees of the absolute TCP poses, averaged over arms. Always
    in float32 (no autocast)."""
    with torch.autocast(device_type=state.device.type, enabled=False):
        state, pred, target = state.float(), pred.float(), target.float()
        # (B, A, 3), (B, A, 3, 3)
        s_pos, s_rot, _ = unpack(normalizer.unnormalize_states(state), n_arms)
        s_pos, s_rot = s_pos[:, None], s_rot[:, None]
        p_pred, r_pred, _ = to_absolute(s_pos, s_rot, normalizer.unnormalize_actions(pred), n_arms)
        p_true, r_true, _ = to_absolute(
            s_pos, s_rot, normalizer.unnormalize_actions(target), n_arms
        )
        translation = (p_pred - p_true).norm(dim=-1).mean(-1) * 1000.0
        rotation = torch.rad2deg(rotation_angle(r_pred, r_true)).mean(-1)
    return translation, rotation


class StepwiseMean(Metric):
    """Mean of a (B, H) quantity over valid entries, overall and per chunk step:
    compute() -> (overall, (H,) curve)."""

    full_state_update = False

    def __init__(self, horizon: int):
        super().__init__()
        self.add_state(
            "total", default=torch.zeros(horizon, dtype=torch.float64), dist_reduce_fx="sum"
        )
        self.add_state(
            "count", default=torch.zeros(horizon, dtype=torch.float64), dist_reduce_fx="sum"
        )

    def update(self, values: torch.Tensor, mask: torch.Tensor) -> None:
        m = mask.to(torch.float64)
        self.total += (values.double() * m).sum(0)
        self.count += m.sum(0)

    def compute(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Steps without any valid entry are NaN in the curve (never a misleading 0)."""
        overall = self.total.sum() / self.count.sum().clamp_min(1.0)
        curve = torch.where(self.count > 0, self.total / self.count.clamp_min(1.0), torch.nan)
        return overall.float(), curve.float()


def report_steps(horizon: int) -> list[int]:
    """The 1-indexed chunk steps logged as scalars: 1, H/2 and H."""
    return sorted({1, max(1, horizon // 2), horizon})


class FlowModule(L.LightningModule):
    """What stages 1 and 2 share: a `self.teacher`, the flow loss in `self.mode`, validation with
    open-loop errors."""

    mode = "conditioned"
    stage = 1
    monitor = "val/flow_loss"  # what best.ckpt minimises

    teacher: TemporalTeacher
    cfg: DictConfig

    def _init_metrics(self) -> None:
        self.val_translation = StepwiseMean(self.teacher.horizon)
        self.val_rotation = StepwiseMean(self.teacher.horizon)

    @property
    def optim_cfg(self):
        return self.cfg[f"stage{self.stage}"]

    @property
    def vocab(self) -> list[str]:
        return self.teacher.vocab

    def normalizer_state(self) -> dict:
        """The teacher's normalizer statistics (for DemoDataModule(cfg,
        normalizer_state=..., vocab=...))."""
        return {
            k: v.detach().cpu().clone() for k, v in self.teacher.normalizer.state_dict().items()
        }

    def on_train_start(self) -> None:
        if not bool(self.teacher.normalizer.fitted):
            raise RuntimeError(
                "the teacher's normalizer is not fitted: pass normalizer_state (the datamodule's "
                "normalizer.state_dict()), so the checkpoint carries the statistics of its data"
            )

    def _val_generator(self, batch_idx: int) -> torch.Generator:
        return torch.Generator(device=self.device).manual_seed(
            int(self.cfg.run.seed) * 1_000_003 + 7919 + batch_idx
        )

    def losses(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None, prefix=None
    ) -> dict[str, torch.Tensor]:
        """{"flow": the flow loss in self.mode} (stage 1 adds "torque" for a teacher
        with a torque head)."""
        return {"flow": flow_loss(self.teacher, batch, self.mode, generator, prefix=prefix)}

    def loss_weights(self) -> dict[str, float]:
        """The weight of every loss term of `losses` beside "flow" in the
        minimised sum (none here)."""
        return {}

    def on_after_batch_transfer(self, batch: dict, dataloader_idx: int) -> dict:
        """Training batches get the recipe's random image shift (data.augment_shift_px; validation's
        never do), drawn from the run seed and the global step."""
        pad = int(self.cfg.data.augment_shift_px)
        if pad and self.trainer is not None and self.trainer.training and "images" in batch:
            seed = int(self.cfg.run.seed) * 1_000_003 + 104_729 + int(self.trainer.global_step)
            generator = torch.Generator(device=batch["images"].device).manual_seed(seed)
            batch = {**batch, "images": random_shift(batch["images"], pad, generator)}
        return batch

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        b = batch["actions"].shape[0]
        losses = self.losses(batch)
        for name, value in losses.items():
            self.log(f"train/{name}_loss", value, prog_bar=name == "flow", batch_size=b)
        loss = losses["flow"]
        for name, weight in self.loss_weights().items():
            loss = loss + weight * losses[name]
        if len(losses) > 1:
            self.log("train/loss", loss, batch_size=b)
        scheduler = self.lr_schedulers()
        if scheduler is not None:
            self.log("train/lr", scheduler.get_last_lr()[0], batch_size=b)
        return loss

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        b = batch["actions"].shape[0]
        prefix = self.teacher.encode_prefix(batch["images"], batch["tokens"], batch["token_mask"])
        for name, value in self.losses(
            batch, self._val_generator(batch_idx), prefix=prefix
        ).items():
            self.log(
                f"val/{name}_loss", value, prog_bar=name == "flow", batch_size=b, sync_dist=True
            )
        self.extra_validation(batch, batch_idx, prefix)
        if batch_idx < int(self.cfg.trainer.eval_batches):
            g = self._val_generator(batch_idx + 100_003)
            eps = torch.randn(
                batch["actions"].shape,
                generator=g,
                device=self.device,
                dtype=batch["actions"].dtype,
            )
            history = (batch["force"], batch["force_mask"]) if self.mode == "conditioned" else None
            chunk = self.teacher.sample(prefix, batch["state"], history, eps, self.mode)
            trans, rot = open_loop_errors(
                self.teacher.normalizer,
                self.teacher.n_arms,
                batch["state"],
                chunk,
                batch["actions"],
            )
            self.val_translation.update(trans, batch["action_mask"])
            self.val_rotation.update(rot, batch["action_mask"])

    def extra_validation(self, batch: dict[str, torch.Tensor], batch_idx: int, prefix) -> None:
        """Hook for further validation metrics (stage 2 logs the frozen teacher's
        conditioned loss)."""

    def on_validation_epoch_end(self) -> None:
        curves = {}
        for name, metric in (
            ("translation_error_mm", self.val_translation),
            ("rotation_error_deg", self.val_rotation),
        ):
            if not bool((metric.count > 0).any()):
                continue
            overall, curve = metric.compute()
            # the metric is synced already: the mean of equals
            self.log(f"val/{name}", overall, sync_dist=True)
            for j in report_steps(curve.numel()):
                if bool(
                    torch.isfinite(curve[j - 1])
                ):  # no valid sample reached step j in the eval batches
                    self.log(f"val/{name}_step{j}", curve[j - 1], sync_dist=True)
            curves[name] = curve.cpu()
            metric.reset()
        if curves and not self.trainer.sanity_checking:
            self._log_curve_figure(curves)

    def _log_curve_figure(self, curves: dict[str, torch.Tensor]) -> None:
        from lightning.pytorch.loggers import TensorBoardLogger

        loggers = [lg for lg in self.loggers if isinstance(lg, TensorBoardLogger)]
        if not loggers or self.global_rank != 0:
            return
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(curves), figsize=(4 * len(curves), 3), squeeze=False)
        for ax, (name, curve) in zip(axes[0], curves.items(), strict=True):
            ax.plot(range(1, curve.numel() + 1), curve.numpy())
            ax.set_xlabel("chunk step j")
            ax.set_ylabel(name)
            ax.grid(alpha=0.3)
        fig.tight_layout()
        for lg in loggers:
            lg.experiment.add_figure(
                "val/open_loop_error_per_step", fig, global_step=self.global_step
            )
        plt.close(fig)

    def configure_optimizers(self) -> dict:
        """Each stage's module defines `trainable_named_parameters` (theta in
        stage 1, phi in stage 2)."""
        return adamw_warmup_cosine(self.trainable_named_parameters(), self.optim_cfg)

    def configure_gradient_clipping(
        self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None
    ) -> None:
        """Clip the gradient norm at stageN.grad_clip (a Trainer(gradient_clip_val=...)
        takes precedence)."""
        clip = (
            gradient_clip_val if gradient_clip_val is not None else float(self.optim_cfg.grad_clip)
        )
        if clip and clip > 0:
            self.clip_gradients(
                optimizer,
                gradient_clip_val=clip,
                gradient_clip_algorithm=gradient_clip_algorithm or "norm",
            )

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["teacher_spec"] = self.teacher.spec()
        checkpoint["fdl_stage"] = self.stage


class TeacherModule(FlowModule):
    """The stage-1 LightningModule: trains theta (everything but the agnostic mode's phi) in
    mode "conditioned"."""

    mode = "conditioned"
    stage = 1
    # what stage 1 trains (fdl.methods.implicit_rdp.training_module: the ImplicitRDP policy)
    network = TemporalTeacher

    def __init__(
        self,
        cfg,
        vocab: list[str],
        n_arms: int,
        n_cameras: int,
        normalizer_state: dict | None = None,
    ):
        super().__init__()
        self.cfg = as_run_config(cfg)
        self.save_hyperparameters(
            {
                "cfg": OmegaConf.to_container(self.cfg, resolve=True),
                "vocab": list(vocab),
                "n_arms": int(n_arms),
                "n_cameras": int(n_cameras),
            }
        )
        self.teacher = self.network.from_config(self.cfg, list(vocab), n_arms, n_cameras)
        if normalizer_state is not None:
            self.teacher.normalizer.load_state_dict(normalizer_state)
        self._init_metrics()

    def trainable_named_parameters(self) -> list:
        return self.teacher.theta_named_parameters()

    def losses(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None, prefix=None
    ) -> dict[str, torch.Tensor]:
        if self.teacher.torque_head is None:
            return super().losses(batch, generator, prefix)
        terms = flow_terms(self.teacher, batch, self.mode, generator, prefix=prefix)
        torques = self.teacher.predict_torques(terms.hidden)
        return {
            "flow": terms.loss,
            "torque": masked_mse(torques, batch["future_force"], batch["action_mask"]),
        }

    def loss_weights(self) -> dict[str, float]:
        return (
            {"torque": float(self.cfg.model.torque_loss_weight)}
            if self.teacher.torque_head is not None
            else {}
        )
