"""any2policy: teleop logs -> multimodal LeRobot datasets -> Any2Policy policies."""
__version__ = "0.1.0"
