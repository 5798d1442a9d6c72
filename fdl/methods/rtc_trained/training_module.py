"""Stage 1 of model.architecture = rtc_trained: the Temporal Teacher trained
with committed prefixes.

    module = PrefixTrainingModule(cfg, vocab, n_arms, n_cameras, normalizer_state=...)
        # fdl.training picks it

Each batch draws its samples' delays from the run's schedule after the flow noise and time, from the
same generator (prefix_conditioning.prefix_flow_loss), so every validation pass draws the same
delays and a resumed run the draws of an uninterrupted one.
"""

from __future__ import annotations

import torch

from fdl.methods.rtc_trained.prefix_conditioning import PrefixTeacher, prefix_flow_loss
from fdl.stages.teacher import TeacherModule


class PrefixTrainingModule(TeacherModule):
    """TeacherModule whose flow loss commits each sample's first d steps (prefix_conditioning)."""

    network = PrefixTeacher

    def losses(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None, prefix=None
    ) -> dict[str, torch.Tensor]:
        return {
            "flow": prefix_flow_loss(
                self.teacher,
                batch,
                generator,
                self.cfg.schedule,
                float(self.cfg.data.image_hz),
                prefix,
            )
        }
