"""The `any2policy` command line: one entry point, one subcommand per stage of the pipeline.

Subcommands are looked up in :data:`COMMANDS` and their modules imported only when used, so
`any2policy --help` answers instantly (torch, lerobot and mujoco are heavy imports).

A command module defines ``COMMANDS = {name: (add_arguments, run)}`` where ``add_arguments(parser)``
declares the flags and ``run(args) -> int`` does the work. User errors (:class:`Any2PolicyError`)
are printed as one line, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from any2policy import __version__
from any2policy.common.errors import Any2PolicyError

# name -> (module, one-line help). Ordered as the data flows.
COMMANDS: dict[str, tuple[str, str]] = {
    "inspect": ("any2policy.data.commands", "List every topic of a recording (type, encoding, count, rate, span), or a dataset's features."),
    "recipe": ("any2policy.data.commands", "Print an auto-generated conversion recipe (YAML) for a recording."),
    "convert": ("any2policy.data.commands", "Convert recordings into a LeRobot v3 dataset + per-episode MCAP."),
    "record-sim": ("any2policy.envs.commands", "Record the simulated Meta-World teleop suite as ROS 2 MCAP files."),
    "cache": ("any2policy.encoders.commands", "Encode a dataset with frozen encoders into a memory-mapped cache."),
    "fit-speech": ("any2policy.encoders.commands", "Fit a speech encoder into the text space on a dataset's instructions."),
    "train": ("any2policy.train.commands", "Train the Any2Policy policy by behaviour cloning on a dataset."),
    "eval": ("any2policy.eval.commands", "Evaluate a policy per instruction x observation pairing in MuJoCo."),
    "rl": ("any2policy.rl.commands", "Online RL (SAC / DrQ-v2, optional TSAR auxiliary) in MuJoCo."),
    "skills": ("any2policy.rl.commands", "Unsupervised skill discovery (CSF / DIAYN-style) in MuJoCo."),
    "demo": ("any2policy.demo", "The main job end to end: record -> convert -> fit speech -> cache -> train (+ controls) -> eval."),
}


def _top_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="any2policy",
        description="Teleop logs -> multimodal LeRobot datasets -> Any2Policy policies, evaluated per modality pairing.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="commands:\n" + "\n".join(f"  {n:<11} {h}" for n, (_, h) in COMMANDS.items())
        + "\n\nRun `any2policy COMMAND --help` for the flags of one command.",
    )
    p.add_argument("--version", action="version", version=f"any2policy {__version__}")
    p.add_argument("command", nargs="?", choices=list(COMMANDS), metavar="COMMAND")
    return p


def build_command_parser(name: str) -> tuple[argparse.ArgumentParser, object]:
    """Import the module behind `name` and return (its parser, its run function)."""
    module_name, help_text = COMMANDS[name]
    module = importlib.import_module(module_name)
    add_arguments, run = module.COMMANDS[name]
    p = argparse.ArgumentParser(prog=f"any2policy {name}", description=help_text)
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    p.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    add_arguments(p)
    return p, run


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    top = _top_parser()
    if not argv or argv[0] in ("-h", "--help", "--version"):
        top.parse_args(argv or ["--help"])
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        top.error(f"unknown command {name!r} (choose from {', '.join(COMMANDS)})")
    from any2policy.common.log import setup_logging

    parser, run = build_command_parser(name)
    args = parser.parse_args(rest)
    setup_logging(-1 if args.quiet else args.verbose)
    try:
        return int(run(args) or 0)
    except Any2PolicyError as e:
        print(f"any2policy {name}: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"any2policy {name}: interrupted; finished work is kept (run the same command again to continue; some commands take --resume)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
