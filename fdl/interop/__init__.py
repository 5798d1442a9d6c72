"""LeRobotDataset v3.0 in and out of fdl's layout (docs/training.md: own LeRobot recordings).

    lerobot_format   the v3.0 layout both directions share: paths, fdl's per-arm features, stats
    video            MP4 encoding and decoding through PyAV
    lerobot_export   an fdl dataset -> a LeRobotDataset v3.0 directory (fdl export dataset)
    lerobot_import   a LeRobotDataset v3.0 directory -> an fdl dataset (fdl import lerobot)

They need the optional extra lerobot (pyarrow, av): pip install -e '.[lerobot]'. fdl never imports
lerobot.
"""
