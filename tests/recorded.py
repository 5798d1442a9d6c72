"""A small recorded dataset for the format tests: short usb_insertion episodes, failed ones kept.

path = record_dataset(root, episodes=2, image_size=32, seconds=0.6) # root/usb_insertion-
default-32px, where a config with data.root=root, data.image_size=32 trains
"""

from pathlib import Path

from sim.dataset import write_episode, write_info
from sim.recorder import RecorderConfig, dataset_info, record_episode

TASK = "usb_insertion"


def record_dataset(
    root: Path, episodes: int = 2, image_size: int = 32, seconds: float = 0.6
) -> Path:
    """Record `episodes` episodes of `seconds` (seeds 0, 1, ...) where training reads them."""
    config = RecorderConfig.with_image_size(image_size, time_limit_s=seconds)
    path = Path(root) / f"{TASK}-default-{image_size}px"
    path.mkdir(parents=True)
    write_info(path, dataset_info(TASK, "default", 0, True, False, config))
    for seed in range(episodes):
        write_episode(path, record_episode(TASK, seed=seed, config=config).episode)
    return path
