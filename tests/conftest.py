"""Shared test setup: offline, headless, real recordings from ../shared/data/real."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
os.environ.setdefault("ANY2POLICY_NO_PROGRESS", "1")
# Each xdist worker gets one core: more torch threads than cores made small steps 60x slower here.
os.environ.setdefault("OMP_NUM_THREADS", "1")

from any2policy.common.mujoco_setup import setup_mujoco

setup_mujoco()  # torch._dynamo before any mujoco import (segfault otherwise)

import torch

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The real public recordings (read-only). Tests skip only if the shared folder is absent."""
    if not REAL.is_dir():
        pytest.skip(f"real recordings not found at {REAL}")
    return REAL


@pytest.fixture(scope="session")
def pt():
    """benchmarks/paper_tables.py as a module (it is a script, not part of the package)."""
    import sys

    from _bench import load_benchmark

    yield load_benchmark("paper_tables")
    del sys.modules["paper_tables"]
