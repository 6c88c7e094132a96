"""Stage 1: raw recordings -> aligned episodes -> LeRobot v3 datasets and per-episode MCAP.

read (`readers/`) -> normalise (`messages.py`) -> segment + align (`sync.py`) -> point clouds
(`pointcloud.py`) -> write (`writers/`). `convert.py` drives it.
"""
