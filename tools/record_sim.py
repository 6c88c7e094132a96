#!/usr/bin/env python
"""Record the simulated suite: same flags as `any2policy record-sim` (see docs/sim_suite.md)."""

import sys

from any2policy.cli import main

if __name__ == "__main__":
    sys.exit(main(["record-sim", *sys.argv[1:]]))
