"""Writers: AlignedEpisode -> LeRobot dataset (lerobot.py), Foxglove episode MCAP, card; ROS 2 MCAP for synthesis."""
