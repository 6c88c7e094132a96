#!/usr/bin/env python
"""Convert recordings into a LeRobot v3 dataset: ``tools/convert.py INPUT... --out DIR [--recipe R]``.

A thin entry point over the library; the same as ``any2policy convert`` (see docs/convert.md).
"""

import sys

from any2policy.cli import main

if __name__ == "__main__":
    sys.exit(main(["convert", *sys.argv[1:]]))
