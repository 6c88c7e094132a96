"""Readers: one interface over MCAP, ROS 1 bags, ROS 2 bag folders and plain folders.

Use :func:`open_recording` (``registry.py`` picks the reader by what the path is); ``base.py`` holds the
contract every reader implements; :func:`register_reader` adds a format (docs/extending.md).
"""

from any2policy.data.readers.registry import open_recording, register_reader

__all__ = ["open_recording", "register_reader"]
