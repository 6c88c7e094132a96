"""Readers: one interface over MCAP, ROS 1 bags, ROS 2 bag folders and plain folders.

Use :func:`open_recording` (``registry.py`` picks the reader by what the path is); ``base.py`` holds the
contract every reader implements.
"""

from any2policy.data.readers.registry import open_recording

__all__ = ["open_recording"]
