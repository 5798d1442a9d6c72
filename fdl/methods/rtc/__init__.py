"""Real-time chunking (Black et al. 2025), inference-time guidance on the directly executed Temporal
Teacher: the method `rtc`.

    sampler(cfg)     every query after an episode's first guided towards the previous chunk's
                     committed steps (guidance.RealTimeChunking; the weights and the
                     mask: guidance.guidance)

docs/evaluation.md ("Real-time chunking") states the method, its deviations from the
paper and its tests.
"""

from omegaconf import DictConfig

from fdl.methods.rtc.guidance import RealTimeChunking, RtcSettings

__all__ = ["sampler"]


def sampler(cfg: DictConfig) -> RealTimeChunking:
    """The guided sampler from deploy.rtc_* and the chunk rate (data.image_hz)."""
    d = cfg.deploy
    return RealTimeChunking(
        settings=RtcSettings(
            max_guidance=float(d.rtc_max_guidance),
            mask=str(d.rtc_mask),
            chunk_hz=float(cfg.data.image_hz),
            latency_factor=float(d.rtc_latency_factor),
        )
    )
