"""`any2policy demo` (what `make demo` runs): the main job end to end on the embedded simulated suite.

    record the `small` Meta-World suite (ROS 2 MCAP)  ->  convert (LeRobot v3 + sidecar)  ->
    fit the speech encoder  ->  cache frozen features  ->  train Any2Policy  ->
    train the blind / instruction-blind controls  ->  evaluate every pairing (+ the controls)  ->
    print the Table-1 layout and where everything is.

Each stage runs the public command a user would type (so the demo exercises the real CLI), in its
own process, and writes `OUT/stages/<stage>.json` when it finished. A rerun skips finished stages and
passes `--resume` to the ones that can continue half-done work, so an interrupted demo picks up where
it stopped. Budget on 2 CPU cores: <= 30 minutes in total (measured times per stage: `docs/results.md`).
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from any2policy.common.errors import Any2PolicyError, ConfigError
from any2policy.common.io import atomic_write_json, atomic_write_text
from any2policy.common.log import get_logger

log = get_logger(__name__)
REPO = Path(__file__).resolve().parents[1]


@dataclass
class DemoConfig:
    """Sizes of the demo run; the defaults fit the 30-minute budget on 2 cores."""

    out: str = "runs/demo"  # everything goes under here
    size: str = "small"  # simulated suite size (record-sim --size)
    record_episodes: int = 0  # episodes per task (0 = the size's default; small: 20, i.e. 14 train episodes)
    train_layouts: str = "family"  # multi-goal training scenes: shared by the family's goals (family) or per goal
    workers: int = 2  # processes for record / convert / cache / eval
    # Measured on 2 cores: 0.26 s per step at global batch 64 over 2 torchrun processes with one torch
    # thread each (two threads per process oversubscribe the cores: 20x slower), a 2-frame video
    # window and 4-frame demos.
    train_steps: int = 1500  # Any2Policy optimiser steps
    batch_size: int = 64  # global training batch (split over the torchrun processes)
    video_frames: int = 2  # observation video window (current + 1 past frame)
    demo_frames: int = 4  # frames sampled from an instruction demo video
    d_model: int = 128  # policy width: a CPU-sized model (the paper-sized default is 256 x 4 blocks)
    n_layer: int = 2  # policy transformer blocks
    # The paper's history-action token is off here: on the noisy teleop data (pauses, corrections)
    # the policy with it learnt to repeat its own previous action and stalled in closed loop (measured:
    # a constant action after 3 steps on a training seed), the copycat failure of behaviour cloning.
    history_action: bool = False
    # Action chunks of 8 (ACT-style targets; the agent executes the first action of each chunk). The
    # evidence is weak either way (docs/results.md): this all-modality model scored text -> image 10/54
    # with chunks vs 4/54 with single actions (session 4), a text + image model 12 % vs 22 % of 90
    # (session 3). ACT's temporal ensembling of the chunks scored 5/54 (`any2policy eval --temporal-ensemble`).
    chunk_size: int = 8
    # One more image token that reads the flattened 9x9 grid (`policy.image_grid_token`), so where the
    # button or handle is becomes a linear function of the input, as for the instruction-blind MLP.
    # Measured on the demo's data (4 image pairings x 9 tasks x 6 episodes, docs/results.md, session 7):
    # 46/216 with it vs 34/216 without, stock tasks 39/72 vs 25/72 (a second run with FiLM as well:
    # 48/215, 40/71); the text + image model's stock tasks 24/36 vs 14/36.
    image_grid_token: int = 16
    # Speech instructions through an encoder fitted into the text space on the dataset's training
    # instructions (`any2policy fit-speech`, any2policy.encoders.speech; ~2 min) instead of the seeded
    # log-mel conv, whose tokens carry the sound of a clip but not its words.
    speech_encoder: bool = True
    train_procs: int = 2  # torchrun processes for training (data parallel, one per core, 1 thread each)
    control_steps: int = 1500  # steps for each control MLP
    episodes: int = 2  # test episodes per task x pairing for Any2Policy
    control_episodes: int = 4  # test episodes per task for each control (on text:image)
    pairs: str = "table1"  # pairings evaluated (the 12 of Table 1; `all` adds Table 4's combinations)
    seed: int = 0  # one seed for recording, training and evaluation
    eval_seed: int = 10_000  # first test seed (episode i uses eval_seed + i)


@dataclass
class Stage:
    name: str  # short stage name (also the marker file name)
    describe: str  # one line shown in the progress report
    run: Callable[[], None]  # does the work; raises on failure
    outputs: list[Path] = field(default_factory=list)  # must exist for a finished stage to be skipped
    needs: str = ""  # a stage that must have succeeded first (an evaluation needs its model trained)
    clear: Callable[[], None] | None = None  # removes what an earlier run logged, when `needs` runs again


def _cli(*args: str, procs: int = 1) -> None:
    """Run `any2policy ARGS` in a fresh process (own GL contexts, memory returned after each stage).

    procs > 1 launches it under torchrun (data parallel, one process per core: what training uses).
    """
    launch = ["-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={procs}"] if procs > 1 else []
    cmd = [sys.executable, *launch, "-m", "any2policy.cli", *args]
    # the logged line runs as it reads (a user copies it): torchrun needs the module, not the script name
    log.info("$ %s %s", f"torchrun --standalone --nproc_per_node {procs} -m any2policy.cli" if procs > 1 else "any2policy",
             " ".join(shlex.quote(a) for a in args))
    # One torch thread per process: the stages run 2 worker processes on 2 cores, and more threads than
    # cores made a training step 20x slower here.
    env = {"OMP_NUM_THREADS": "1", **os.environ, "HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}
    rc = subprocess.run(cmd, env=env, check=False).returncode
    if rc != 0:
        raise Any2PolicyError(f"stage command failed (exit {rc}): any2policy {' '.join(args)}")


def policy_config_yaml(cfg: DemoConfig) -> str:
    """The demo's policy as a `--config` file: every observation modality (video included) and every
    instruction modality, the paper's "any" model, at the CPU-sized width and depth of `cfg`; the rest
    is the policy's default. benchmarks/paper_tables.py trains every one of its models from it too."""
    return ("policy:\n"
            "  observations: [image, video, pointcloud, state]\n"
            "  instructions: [text, audio, image_goal, video_demo]\n"
            f"  d_model: {cfg.d_model}\n  n_layer: {cfg.n_layer}\n  n_head: 4\n"
            f"  video_frames: {cfg.video_frames}\n  demo_frames: {cfg.demo_frames}\n"
            f"  history_action: {str(cfg.history_action).lower()}\n  chunk_size: {cfg.chunk_size}\n"
            f"  image_grid_token: {cfg.image_grid_token}\n")


def speech_dir(cfg: DemoConfig) -> Path:
    """Where the demo's `fit-speech` stage writes the speech encoder (and its encoders.yaml)."""
    return Path(cfg.out) / "speech"


def encoders_spec(cfg: DemoConfig) -> str:
    """The `--encoders` every stage after the speech fit uses: its encoder config, or the builtin preset."""
    return str(speech_dir(cfg) / "encoders.yaml") if cfg.speech_encoder else "builtin"


def build_stages(cfg: DemoConfig) -> list[Stage]:
    out = Path(cfg.out)
    rec, ds, run, ev, ctl = out / "recordings", out / "dataset", out / "run", out / "eval", out / "controls"
    speech, encoders = speech_dir(cfg), encoders_spec(cfg)
    recipe = REPO / "datasets" / "metaworld-any" / "recipe.yaml"
    w = str(cfg.workers)

    def train() -> None:
        yaml_path = out / "train_config.yaml"
        atomic_write_text(yaml_path, policy_config_yaml(cfg))
        _cli("train", "--dataset", str(ds), "--out", str(run), "--config", str(yaml_path), "--encoders", encoders, "--steps",
             str(cfg.train_steps), "--batch-size", str(cfg.batch_size), "--preset", "sim", "--seed", str(cfg.seed),
             "--threads", "1",
             *(["--resume"] if (run / "config.yaml").exists() else []), procs=cfg.train_procs)

    def train_controls() -> None:
        from any2policy.eval.controls import ControlConfig, train_control

        for kind in ("blind", "instruction-blind"):
            if not (ctl / kind / "control.json").exists():
                train_control(ds, ctl / kind, ControlConfig(kind=kind, steps=cfg.control_steps, seed=cfg.seed), encoders)

    def evaluate() -> None:
        common = ["--suite", "metaworld-any", "--dataset", str(ds), "--workers", w, "--out", str(ev),
                  "--seed", str(cfg.eval_seed), "--no-report"]
        for kind in ("blind", "instruction-blind"):
            _cli("eval", "--policy", str(ctl / kind), "--pairs", "text:image", "--episodes",
                 str(cfg.control_episodes), *common)
        _cli("eval", "--policy", str(run), "--pairs", cfg.pairs, "--episodes", str(cfg.episodes),
             "--label", "any2policy", *common[:-1])

    fit_speech = [Stage("speech", "fit the speech encoder on the dataset's training instructions (espeak-ng voices)",
                        lambda: _cli("fit-speech", str(ds), "--out", str(speech)), [speech / "encoders.yaml"])] \
        if cfg.speech_encoder else []
    return [
        Stage("record", f"record the {cfg.size} simulated suite (ROS 2 MCAP, scripted teleop)",
              lambda: _cli("record-sim", "--suite", "metaworld-any", "--size", cfg.size, "--out", str(rec),
                           "--workers", w, "--seed", str(cfg.seed), "--train-layouts", cfg.train_layouts, "--resume",
                           *(["--episodes", str(cfg.record_episodes)] if cfg.record_episodes else [])),
              [rec / "suite.json"]),
        Stage("convert", "convert the recordings into a LeRobot v3 dataset + instruction assets",
              # Depth as raw 16-bit images: lossless like HEVC, several times faster to write; the point
              # clouds are made from the depth before either codec, so the policy sees the same clouds.
              lambda: _cli("convert", str(rec), "--out", str(ds), "--recipe", str(recipe), "--workers", w,
                           "--resume", "--depth-codec", "image"), [ds / "meta" / "info.json"]),
        *fit_speech,
        Stage("cache", "encode every frame and instruction asset with the frozen encoders",
              lambda: _cli("cache", str(ds), "--encoders", encoders, "--workers", w), [ds / "cache"]),
        Stage("train", "train Any2Policy on all modalities (behaviour cloning)", train, [run / "pretrained_model"]),
        Stage("controls", "train the blind (state) and instruction-blind (image + state) controls",
              train_controls, [ctl / "blind" / "control.json", ctl / "instruction-blind" / "control.json"]),
        Stage("eval", "evaluate every instruction x observation pairing in MuJoCo (+ controls)", evaluate,
              [ev / "episodes.jsonl"]),
    ]


def _fmt_s(s: float) -> str:
    return f"{int(s // 60)}m{int(s % 60):02d}s"


def run_stages(stages: list[Stage], marks: Path) -> float:
    """Run each stage unless its marker and outputs exist; a failing stage leaves no marker. Returns seconds."""
    t_all = time.perf_counter()
    for i, st in enumerate(stages, 1):
        mark = marks / f"{st.name}.json"
        head = f"[{i}/{len(stages)}] {st.name:<8} {st.describe}"
        if mark.exists() and all(p.exists() for p in st.outputs):
            prev = json.loads(mark.read_text())
            print(f"{head}: done earlier ({_fmt_s(prev['seconds'])}), skipped", flush=True)
            continue
        print(f"{head} ...", flush=True)
        t0 = time.perf_counter()
        st.run()
        missing = [str(p) for p in st.outputs if not p.exists()]
        if missing:
            raise Any2PolicyError(f"stage {st.name} finished without writing {', '.join(missing)}")
        dt = time.perf_counter() - t0
        atomic_write_json(mark, {"stage": st.name, "seconds": round(dt, 1), "finished": time.time()})
        print(f"{head}: done in {_fmt_s(dt)} (total {_fmt_s(time.perf_counter() - t_all)})", flush=True)
    return time.perf_counter() - t_all


def run_demo(cfg: DemoConfig) -> int:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "demo_config.json", asdict(cfg))
    seconds = run_stages(build_stages(cfg), out / "stages")
    return _final_report(cfg, seconds)


def _image_margin(records) -> str:
    """The demo's acceptance line: pairings with image observations against each control.

    The blind control (state only) is the bar the demo must clear; the instruction-blind one (scene +
    state, no instruction) says how much of that the instruction is worth, and it has often been higher
    (docs/results.md), so it is printed too rather than left to the table. Each control is compared on the
    scenes (task, seed) it shares with the policy's episodes: the controls run on more seeds a task than
    the policy (`control_episodes`), and their other seeds say nothing about the policy's."""
    from any2policy.eval.report import CONTROLS, control_scenes, paired_with_control

    mine = [r for r in records if r.policy == "any2policy" and "image" in r.pairing.split(":")[1].split("+")]
    scenes = control_scenes(records)
    if not mine or not any(ctl == "blind" for ctl, _, _ in scenes):
        return "image-observation pairings vs blind control: not measured (a stage is missing)"
    a = sum(r.success for r in mine) / len(mine)
    parts = []
    for control in CONTROLS:
        shared = paired_with_control(mine, scenes, control)
        if shared:
            ours, theirs = (sum(x) / len(shared) for x in zip(*shared))
            on = "" if len(shared) == len(mine) else f" (any2policy {100 * ours:.0f} % on them)"
            parts.append(f"{control} control {100 * theirs:.0f} % on the scenes of {len(shared)} of them{on} -> "
                         f"margin {100 * (ours - theirs):+.0f} points")
    if not parts:
        return (f"image-observation pairings: {100 * a:.0f} % of {len(mine)} episodes; no control was run on "
                "their scenes (task, seed): no margin")
    return f"image-observation pairings: {100 * a:.0f} % of {len(mine)} episodes vs " + "; ".join(parts)


def _final_report(cfg: DemoConfig, seconds: float) -> int:
    from any2policy.eval.records import read_records
    from any2policy.eval.report import render_markdown, summary_lines, write_report

    out = Path(cfg.out)
    ev = out / "eval"
    records = read_records([ev / "episodes.jsonl"])
    paths = write_report(records, ev, title="any2policy demo: evaluation of the small simulated suite")
    md = render_markdown(records)
    table1 = md.split("### Table 4")[0].split("### Table 1", 1)[-1]
    print("\nTable 1 layout (success % [95 % Wilson CI] (margin over the controls)):\n### Table 1" + table1)
    print("\n".join(summary_lines(records)))
    print(_image_margin(records))
    print("\nWhere things are:")
    for label, p in [("dataset (LeRobot v3)", out / "dataset"), ("dataset card", out / "dataset" / "README.md"),
                     ("training run", out / "run"), ("model card", out / "run" / "README.md"),
                     ("checkpoints", out / "run" / "checkpoints"), ("exported policy", out / "run" / "pretrained_model"),
                     ("per-episode log", ev / "episodes.jsonl"), *[(k, v) for k, v in paths.items()],
                     ("rollout videos", ev / "videos")]:
        print(f"  {label:<34} {p}{'' if Path(p).exists() else '   (missing)'}")
    print(f"\ndemo finished in {_fmt_s(seconds)} (this invocation; stages finished earlier are not rerun)")
    return 0


def add_arguments(p) -> None:
    d = DemoConfig()
    p.add_argument("--out", default=d.out, help="output folder (default: %(default)s)")
    p.add_argument("--size", default=d.size, help="simulated suite size: tiny | small | paper (default: %(default)s)")
    p.add_argument("--record-episodes", type=int, default=d.record_episodes,
                   help="episodes per task (default: the size's)")
    p.add_argument("--train-layouts", choices=("task", "family"), default=d.train_layouts,
                   help="multi-goal training scenes per goal or shared by a family's goals (default: %(default)s)")
    p.add_argument("--workers", type=int, default=d.workers, help="worker processes (default: %(default)s)")
    p.add_argument("--train-steps", type=int, default=d.train_steps, help="Any2Policy steps (default: %(default)s)")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="training batch (default: %(default)s)")
    p.add_argument("--control-steps", type=int, default=d.control_steps, help="steps per control (default: %(default)s)")
    p.add_argument("--episodes", type=int, default=d.episodes, help="test episodes per task x pairing (default: %(default)s)")
    p.add_argument("--control-episodes", type=int, default=d.control_episodes,
                   help="test episodes per task for each control (default: %(default)s)")
    p.add_argument("--pairs", default=d.pairs, help="pairings to evaluate (default: %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed, help="seed for recording and training (default: %(default)s)")
    p.add_argument("--no-speech-encoder", dest="speech_encoder", action="store_false",
                   help="encode speech with the seeded log-mel conv instead of fitting the speech encoder")
    p.add_argument("--train-procs", type=int, default=d.train_procs,
                   help="torchrun processes for training, one per core (default: %(default)s)")


def run(args) -> int:
    cfg = DemoConfig(out=args.out, size=args.size, record_episodes=args.record_episodes,
                     train_layouts=args.train_layouts, workers=args.workers, train_steps=args.train_steps,
                     batch_size=args.batch_size, control_steps=args.control_steps, episodes=args.episodes,
                     control_episodes=args.control_episodes, pairs=args.pairs, seed=args.seed,
                     train_procs=args.train_procs, speech_encoder=args.speech_encoder)
    if cfg.workers < 1 or cfg.train_steps < 1 or cfg.episodes < 1 or cfg.train_procs < 1:
        raise ConfigError("--workers, --train-steps, --episodes and --train-procs must be >= 1")
    return run_demo(cfg)


COMMANDS = {"demo": (add_arguments, run)}
