"""Stage 1 of model.architecture = implicit_rdp: train the ImplicitRDP baseline's
slow-fast policy (slow_fast).

    module = ImplicitRDPModule(cfg, vocab, n_arms, n_cameras,
        normalizer_state=datamodule.normalizer.state_dict())
    trainer.fit(module, ImplicitRDPDataModule(cfg))  # fdl.training picks both by model.architecture

The loss is flow matching on the action chunk plus model.implicit_rdp.virtual_target_weight times
the virtual-target regularization, both from one pass (ImplicitRDP.losses). Logs train/flow_loss and
train/virtual_target_loss, and besides stage 1's validation (val/flow_loss, the sampled open-loop
errors) val/virtual_target_loss. Checkpoints are stage-1 checkpoints whose teacher_spec is the
policy's spec, so fdl.stages.agnostic.load_teacher loads the policy and deployment executes it like
the other direct baselines.
"""

from __future__ import annotations

import torch

from fdl.methods.implicit_rdp.slow_fast import ImplicitRDP
from fdl.stages.teacher import TeacherModule


class ImplicitRDPModule(TeacherModule):
    network = ImplicitRDP

    def trainable_named_parameters(self) -> list:
        return list(self.teacher.named_parameters())

    def losses(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None, prefix=None
    ) -> dict[str, torch.Tensor]:
        flow, virtual = self.teacher.losses(batch, generator, prefix)
        return {"flow": flow, "virtual_target": virtual}

    def loss_weights(self) -> dict[str, float]:
        return {"virtual_target": float(self.cfg.model.implicit_rdp.virtual_target_weight)}
