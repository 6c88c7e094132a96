"""LeRobot plugin for the Any2Policy policy (see any2policy.policy)."""
