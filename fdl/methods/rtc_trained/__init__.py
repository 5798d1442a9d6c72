"""Training-time real-time chunking (Black, Ren, Equi, Levine 2025, arXiv 2512.05964; LeRobot's RTC
`mode=trained`): the method `rtc_trained` and the stage-1 architecture
`model.architecture: rtc_trained`.

    Network          the Temporal Teacher that continues a committed prefix
                     (prefix_conditioning.PrefixTeacher)
    TrainingModule   its stage-1 training: each sample's first d steps clean and out of the loss, d
                     drawn from the schedule's delays (training_module)
    DataModule       the demonstrations of the Temporal Teacher (fdl.data.datamodule.DemoDataModule)
    sampler(cfg)     its deployment: each query conditioned on the previous chunk's committed steps,
                     no guidance (committed_prefix)

docs/evaluation.md ("Training-time real-time chunking") states the method, its
deviations and its tests.
"""

from omegaconf import DictConfig

from fdl.data.datamodule import DemoDataModule as DataModule
from fdl.methods.rtc_trained.committed_prefix import CommittedPrefix
from fdl.methods.rtc_trained.prefix_conditioning import PrefixTeacher as Network
from fdl.methods.rtc_trained.training_module import PrefixTrainingModule as TrainingModule

__all__ = ["DataModule", "Network", "TrainingModule", "sampler"]


def sampler(cfg: DictConfig) -> CommittedPrefix:
    """The committed-prefix sampler at the chunk rate (data.image_hz)."""
    return CommittedPrefix(chunk_hz=float(cfg.data.image_hz))
