"""Stage 3: distil the correction student from the paired targets (paper Eq. 11-13).

    module = StudentModule(cfg, n_arms, d_prefix, normalizer_state=teacher.normalizer.state_dict())
    trainer.fit(module, CorrectionDataModule(cfg, teacher, teacher_ckpt))

Loss: sum_j w_j [l(dF_hat_j, dF_j) + lambda_delay l(dD_hat_j, dD_j)] with w_j = beta^(j-1) / sum
and l the mean squared error over the pose channels (normalized coordinates). Variants by config:
student.heads = single trains one head on dF + dD; distill.prediction = full_action trains the
(single) head on P(cond) + Gamma directly. Validation logs val/loss, the per-head MSE and the
fraction of target variance explained (FVE = 1 - SSE / SST) overall and per chunk step.

Trained cache ages. The module is given the training samples' cache ages t - t_k (the datamodule's
train_set `cache_age`, (N,) s) and every checkpoint records their summary under `cache_age`
(fdl.conventions.cache_age.age_summary: min, max, quantiles, histogram);
`load_student(...).cache_age` reads it back (None for a checkpoint that predates it). Deployment
bounds the executor with its max (fdl.deploy.executor, deploy.stale_reference) and the latency study
compares deployed ages with it.
"""

from __future__ import annotations

import lightning as L
import torch
from omegaconf import OmegaConf
from torchmetrics import Metric

from fdl import checkpoints
from fdl.config.schema import StudentConfig, rule_of
from fdl.conventions.cache_age import age_summary
from fdl.conventions.normalizer import Normalizer
from fdl.models.correction_student import CorrectionStudent
from fdl.stages.teacher import adamw_warmup_cosine, as_run_config


def temporal_weights(beta: float, k_steps: int) -> torch.Tensor:
    """(K,) w_j proportional to beta^(j-1), summing to 1."""
    if (problem := rule_of("distill.beta").problem(beta)) is not None:
        raise ValueError(f"distill.beta {problem}, got {beta}")
    w = beta ** torch.arange(k_steps, dtype=torch.float64)
    return (w / w.sum()).float()


def weighted_mse(
    pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor, step_mask: torch.Tensor
):
    """sum_j w_j mean_{samples, channels} (pred - target)^2 over valid steps. pred/target (B,
    K, D), mask (B, K)."""
    per_step = ((pred - target) ** 2).mean(-1) * step_mask  # (B, K)
    return (per_step.sum(0) / step_mask.sum(0).clamp_min(1) * weights).sum()


class ExplainedVariance(Metric):
    """Fraction of target variance explained per chunk step, pooled over the pose channels."""

    full_state_update = False

    def __init__(self, k_steps: int, dim: int):
        super().__init__()
        for name in ("sse", "sum_y", "sum_y2"):
            self.add_state(
                name, torch.zeros(k_steps, dim, dtype=torch.float64), dist_reduce_fx="sum"
            )
        self.add_state("count", torch.zeros(k_steps, 1, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: torch.Tensor, target: torch.Tensor, step_mask: torch.Tensor) -> None:
        m = step_mask[..., None].double()
        y = target.double()
        self.sse += (((pred.double() - y) ** 2) * m).sum(0)
        self.sum_y += (y * m).sum(0)
        self.sum_y2 += (y**2 * m).sum(0)
        self.count += m.sum(0)

    def compute(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(overall FVE, per-step FVE (K,))."""
        sst = self.sum_y2 - self.sum_y**2 / self.count.clamp_min(1)
        per_step = 1 - self.sse.sum(-1) / sst.sum(-1).clamp_min(1e-12)
        overall = 1 - self.sse.sum() / sst.sum().clamp_min(1e-12)
        return overall.float(), per_step.float()


class StudentModule(L.LightningModule):
    monitor = "val/loss"

    def __init__(
        self,
        cfg,
        n_arms: int,
        d_prefix: int,
        normalizer_state: dict | None = None,
        cache_ages: torch.Tensor | None = None,
    ):
        """cache_ages (N,): the training samples' t - t_k (s), summarized into
        self.cache_age (None: unknown)."""
        super().__init__()
        self.cache_age = (
            None
            if cache_ages is None
            else age_summary(torch.as_tensor(cache_ages).double().numpy())
        )
        self.cfg = as_run_config(cfg)
        self.save_hyperparameters(
            {
                "cfg": OmegaConf.to_container(self.cfg, resolve=True),
                "n_arms": int(n_arms),
                "d_prefix": int(d_prefix),
            }
        )
        config = StudentConfig.from_mapping(self.cfg.student)
        self.student = CorrectionStudent(config, n_arms, d_prefix)
        pose_dim = 9 * n_arms
        self.normalizer = Normalizer(10 * n_arms, 10 * n_arms, 6 * n_arms)
        if normalizer_state is not None:
            self.normalizer.load_state_dict(normalizer_state)
        self.register_buffer(
            "weights", temporal_weights(float(self.cfg.distill.beta), config.K), persistent=False
        )
        self.outputs = self._outputs()
        self.fve = torch.nn.ModuleDict(
            {name: ExplainedVariance(config.K, pose_dim) for name in self.outputs}
        )

    def _outputs(self) -> tuple[str, ...]:
        """Which (prediction, target) pairs this variant trains: force+delay, sum, or full."""
        if self.cfg.distill.prediction == "full_action":
            if self.cfg.student.heads != "single":
                raise ValueError(
                    "distill.prediction=full_action needs student.heads=single (one output)"
                )
            return ("full",)
        if self.cfg.distill.prediction != "corrections":
            raise ValueError(
                "distill.prediction must be corrections or full_action, got "
                f"{self.cfg.distill.prediction!r}"
            )
        return ("sum",) if self.cfg.student.heads == "single" else ("force", "delay")

    def forward(self, batch: dict, student=None) -> tuple[torch.Tensor, torch.Tensor]:
        """The student's (dF_hat, dD_hat) on a batch: the module path, or `student` (its
        compiled inference path)."""
        return (student or self.student)(
            batch["context"],
            batch["force"],
            batch["force_mask"],
            batch["state"],
            batch["reference"],
            batch["timing"],
        )

    def pairs(self, batch: dict, student=None) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """{output name: (prediction, target)} (B, K, 9A) for this variant."""
        d_force, d_delay = self(batch, student)
        if self.outputs == ("full",):
            return {"full": (d_force, batch["full_target"])}
        if self.outputs == ("sum",):
            return {"sum": (d_force, batch["force_target"] + batch["delay_target"])}
        return {
            "force": (d_force, batch["force_target"]),
            "delay": (d_delay, batch["delay_target"]),
        }

    def _losses(self, batch: dict, student=None) -> tuple[torch.Tensor, dict, dict]:
        pairs = self.pairs(batch, student)
        mse = {
            name: weighted_mse(p, t, self.weights, batch["step_mask"])
            for name, (p, t) in pairs.items()
        }
        total = sum(
            mse[n] * (float(self.cfg.distill.lambda_delay) if n == "delay" else 1.0) for n in mse
        )
        return total, mse, pairs

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        total, mse, _ = self._losses(batch)
        size = batch["state"].shape[0]
        self.log("train/loss", total, prog_bar=True, batch_size=size)
        for name, value in mse.items():
            self.log(f"train/{name}_mse", value, batch_size=size)
        return total

    def on_validation_epoch_start(self) -> None:
        self._inference = self.student.compile_inference()  # validate the path deployment runs

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        total, mse, pairs = self._losses(batch, self._inference)
        size = batch["state"].shape[0]
        self.log("val/loss", total, prog_bar=True, batch_size=size, sync_dist=True)
        for name, value in mse.items():
            self.log(f"val/{name}_mse", value, batch_size=size, sync_dist=True)
        for name, (pred, target) in pairs.items():
            self.fve[name].update(pred, target, batch["step_mask"])

    def on_validation_epoch_end(self) -> None:
        for name, metric in self.fve.items():
            overall, per_step = metric.compute()
            # the metric is synced already: the mean of equals
            self.log(f"val/fve_{name}", overall, sync_dist=True)
            for j, value in enumerate(per_step, start=1):
                self.log(f"val/fve_{name}_step{j}", value, sync_dist=True)
            metric.reset()

    def configure_optimizers(self) -> dict:
        return adamw_warmup_cosine(self.student.named_parameters(), self.cfg.stage3)

    def configure_gradient_clipping(
        self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None
    ) -> None:
        clip = (
            gradient_clip_val if gradient_clip_val is not None else float(self.cfg.stage3.grad_clip)
        )
        if clip > 0:
            self.clip_gradients(optimizer, gradient_clip_val=clip, gradient_clip_algorithm="norm")

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["student_spec"] = self.student.spec()
        checkpoint["fdl_stage"] = 3
        if self.cache_age is not None:
            checkpoint["cache_age"] = self.cache_age


def load_student(path: str) -> StudentModule:
    """A trained StudentModule (student + normalizer) from a weights-only checkpoint."""
    ckpt = checkpoints.load(path)
    hp = ckpt["hyper_parameters"]
    module = StudentModule(hp["cfg"], hp["n_arms"], hp["d_prefix"])
    module.load_state_dict(ckpt["state_dict"])
    module.cache_age = ckpt.get("cache_age")
    return module.eval()
