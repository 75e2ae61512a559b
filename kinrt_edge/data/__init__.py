"""Demonstrations on disk: the dataset format `collect` writes and `train` reads (numpy), LeRobot v2.1/v3.0
datasets read and v3.0 written (`lerobot_*.py`, pyarrow), the H.264 video writer and reader (`video.py`, PyAV),
and the archetype label files `cluster` writes and `train` and `eval` read."""
