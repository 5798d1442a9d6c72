"""fdl: ForceDelta-VLA reproduced end to end in simulation, every ablation a config overlay."""

__version__ = "0.1.0"
