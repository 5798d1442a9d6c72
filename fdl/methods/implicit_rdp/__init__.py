"""ImplicitRDP (Chen et al. 2025, arXiv 2512.10946), Table II's end-to-end slow-fast visual-force
baseline: the method `implicit_rdp` and the stage-1 architecture `model.architecture: implicit_rdp`
(configs/baselines/).

    Network          the slow-fast policy (slow_fast.ImplicitRDP): one flow-matching
                     network, causal force tokens
    TrainingModule   its stage-1 training with the virtual-target regularization (training_module)
    DataModule       the teacher's windows with each chunk's wrench stream and virtual
                     targets (chunk_data)
    sampler(cfg)     its deployment: the chunk re-generated within itself as wrench samples
                     arrive (regeneration)

docs/evaluation.md ("ImplicitRDP") states the method, its deviations from the paper and its tests.
"""

from omegaconf import DictConfig

from fdl.methods.implicit_rdp.chunk_data import ImplicitRDPDataModule as DataModule
from fdl.methods.implicit_rdp.regeneration import Regeneration, RegenerationSettings
from fdl.methods.implicit_rdp.slow_fast import ImplicitRDP as Network
from fdl.methods.implicit_rdp.training_module import ImplicitRDPModule as TrainingModule

__all__ = ["DataModule", "Network", "TrainingModule", "sampler"]


def sampler(cfg: DictConfig) -> Regeneration:
    """The deployment's sampler from deploy.implicit_rdp_*."""
    d = cfg.deploy
    return Regeneration(
        settings=RegenerationSettings(
            latency_ratio=float(d.implicit_rdp_latency_ratio),
            chunk_period_s=float(d.implicit_rdp_chunk_period_s),
            every_ticks=int(d.implicit_rdp_regen_every_ticks),
        )
    )
