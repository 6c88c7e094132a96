"""Bundled training presets: YAML files in this folder, named by their stem (`any2policy train --config paper`).

The library defaults (`Any2PolicyConfig`, `AuxConfig`, `TrainConfig`) are the recipe that works best as
measured on the simulated suite; a preset is a named departure from them, kept as data rather than as
strings in code. `paper.yaml` is the Any2Policy paper's own layout (its width, depth, history-action
token and single-step actions, no goal readout), for the paper-table comparisons; `privileged-goal.yaml` is
the default recipe with the goal labelled by the simulator's target (the paper tables' `goal-head` row).
"""

from __future__ import annotations

from pathlib import Path

from any2policy.common.errors import ConfigError

PRESETS_DIR = Path(__file__).resolve().parent


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESETS_DIR.glob("*.yaml"))


def resolve_config(spec: str | Path) -> Path:
    """A `--config` value: an existing YAML file, or the name of a bundled preset."""
    path = Path(spec)
    if path.is_file():
        return path
    bundled = PRESETS_DIR / f"{spec}.yaml"
    if bundled.is_file():
        return bundled
    raise ConfigError(f"--config {spec}: no such file, and not a bundled preset ({', '.join(preset_names())})")
