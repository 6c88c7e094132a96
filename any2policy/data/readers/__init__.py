"""Readers: one interface over MCAP, ROS 1 bags, ROS 2 bag folders and plain folders.

Use :func:`any2policy.data.readers.base.open_recording`; see ``base.py`` for the contract.
"""
