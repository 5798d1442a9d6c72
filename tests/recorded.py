"""A small recorded dataset for the format tests: short episodes of one task, failed ones kept.

path = record_dataset(root, episodes=2, image_size=32, seconds=0.6, task="usb_insertion")
# root/usb_insertion-default-32px: where a config with data.root=root, data.image_size=32 trains
"""

from pathlib import Path

from sim.dataset import write_episode, write_info
from sim.recorder import RecorderConfig, dataset_info, record_episode


def record_dataset(
    root: Path,
    episodes: int = 2,
    image_size: int = 32,
    seconds: float = 0.6,
    task: str = "usb_insertion",
) -> Path:
    """Record `episodes` episodes of `seconds` (seeds 0, 1, ...) where training reads them."""
    config = RecorderConfig.with_image_size(image_size, time_limit_s=seconds)
    path = Path(root) / f"{task}-default-{image_size}px"
    path.mkdir(parents=True)
    write_info(path, dataset_info(task, "default", 0, True, False, config))
    for seed in range(episodes):
        write_episode(path, record_episode(task, seed=seed, config=config).episode)
    return path
