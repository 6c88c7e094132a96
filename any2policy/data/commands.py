"""The data-stage CLI commands: `inspect`, `recipe` and `convert`.

Heavy imports (lerobot, torch, the readers) happen inside `run`, so `any2policy inspect --help`
answers instantly.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _add_inspect(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", type=Path,
                   help="a recording (.mcap, .bag, a ROS 2 bag folder or a plain folder) or a LeRobot dataset folder")
    p.add_argument("--no-check", action="store_true",
                   help="read only the index: skip the check of every record, CRC and index entry (large files)")


def _run_inspect(args: argparse.Namespace) -> int:
    from any2policy.data.inspect import inspect_text

    print(inspect_text(args.path, check=not args.no_check))
    return 0


def _add_recipe(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", type=Path, help="a recording to classify topics of")
    p.add_argument("-o", "--output", type=Path, default=None, help="write the YAML here instead of stdout")


def _run_recipe(args: argparse.Namespace) -> int:
    from any2policy.common.errors import ConfigError
    from any2policy.common.io import atomic_write_text
    from any2policy.data.autorecipe import auto_recipe_yaml
    from any2policy.data.lerobot_v2 import lerobot_version

    version = lerobot_version(args.path)
    if version is not None:  # a LeRobot dataset folder: its features are already named
        raise ConfigError(f"{args.path}: a LeRobot {version} dataset needs no recipe"
                          + (f"; `any2policy convert {args.path} --out OUT` upgrades it to v3"
                             if version.startswith("v2") else ""))
    text = auto_recipe_yaml(args.path)
    if args.output is None:
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
    else:
        if args.output.is_dir():
            raise ConfigError(f"{args.output}: -o is a folder; give the recipe file's path, e.g. {args.output / 'recipe.yaml'}")
        atomic_write_text(args.output, text)
    return 0


def _add_convert(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", type=Path, metavar="INPUT",
                   help="recordings (file or bag folder) or folders of recordings, or one LeRobot v2.0 / v2.1 "
                        "dataset folder (upgraded to v3: its complete episodes)")
    p.add_argument("--out", type=Path, required=True, help="the dataset root to write (LeRobot v3)")
    p.add_argument("--recipe", type=Path, default=None, help="recipe.yaml (default: auto recipe of the first input)")
    p.add_argument("--workers", type=int, default=1, help="recordings converted in parallel")
    p.add_argument("--resume", action="store_true", help="reuse finished shards of an earlier (killed) run")
    p.add_argument("--on-error", choices=("skip", "fail"), default="skip",
                   help="skip: report a bad recording and go on (default); fail: stop with non-zero exit")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local worker processes, or Ray remote tasks (ray.init() locally)")
    p.add_argument("--depth-codec", choices=("hevc", "image"), default=None,
                   help="override the recipe: hevc = lerobot depth video (slow), image = raw uint16 mm depth images (fast, large)")
    p.add_argument("--no-mcap", action="store_true", help="do not write the per-episode Foxglove MCAP files")


def _run_convert(args: argparse.Namespace) -> int:
    from any2policy.data.convert import ConvertOptions, convert

    opts = ConvertOptions(
        inputs=list(args.inputs), out=args.out, recipe=args.recipe, workers=args.workers,
        resume=args.resume, on_error=args.on_error, backend=args.backend,
        depth_codec=args.depth_codec, write_mcap=not args.no_mcap,
    )
    summary = convert(opts)
    print(summary.text())
    return summary.exit_code


COMMANDS = {
    "inspect": (_add_inspect, _run_inspect),
    "recipe": (_add_recipe, _run_recipe),
    "convert": (_add_convert, _run_convert),
}
