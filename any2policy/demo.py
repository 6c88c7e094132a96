"""`any2policy demo` (what `make demo` runs): the main job end to end on the embedded simulated suite.

    record the `small` Meta-World suite (ROS 2 MCAP)  ->  convert (LeRobot v3 + sidecar)  ->
    fit the speech encoder  ->  cache frozen features  ->  train Any2Policy  ->
    train the blind / instruction-blind controls  ->  evaluate every pairing (+ the controls)  ->
    print the Table-1 layout and where everything is.

Each stage runs the public command a user would type (so the demo exercises the real CLI), in its
own process, and writes `OUT/stages/<stage>.json` when it finished. A rerun skips finished stages and
passes `--resume` to the ones that can continue half-done work, so an interrupted demo picks up where
it stopped. Budget on 2 CPU cores: <= 30 minutes in total (measured times per stage: `docs/results.md`, "make demo").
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
from any2policy.common.io import atomic_write_json
from any2policy.common.log import get_logger

log = get_logger(__name__)
REPO = Path(__file__).resolve().parents[1]


@dataclass
class DemoConfig:
    """Sizes of the demo run; the defaults fit the 30-minute budget on 2 cores. The model is the library's
    default recipe (`any2policy train` with no config), so the demo reports what a plain training gives."""

    out: str = "runs/demo"  # everything goes under here
    size: str = "small"  # simulated suite size (record-sim --size)
    record_episodes: int = 0  # episodes per task (0 = the size's defaults; small: 60 per family goal, 20 stock)
    train_layouts: str = "family"  # multi-goal training scenes: shared by the family's goals (family) or per goal
    workers: int = 2  # processes for record / convert / cache / eval
    train_steps: int = 0  # Any2Policy optimiser steps (0 = the library default)
    speech_encoder: bool = True  # speech through an encoder fitted into the text space (`any2policy fit-speech`)
    train_procs: int = 2  # torchrun processes for training (data parallel, one per core, 1 thread each)
    control_steps: int = 1500  # steps for the blind control MLP
    # Test scenes per task. Every goal of a family is asked on the same scenes, so a family's 20 scenes give
    # 60 episodes per pairing; fewer pairings are evaluated rather than fewer scenes (docs/evaluation.md).
    scenes: int = 20
    instruction_blind: bool = False  # also train and evaluate the instruction-blind Any2Policy (+ ~12 min)
    seed: int = 0  # seed for recording and the first training seed
    # Training seeds seed, seed+1, ...: the model and its controls are trained at each (one seed is not a
    # measurement here: docs/results.md) and the figures pool them (bootstrap over seeds, then scenes).
    # Seeds after the first are evaluated on the headline pairing only (text -> image with the swap control).
    train_seeds: int = 1
    evals: str = "all"  # what the first seed is evaluated on: "all" (EVALS) or "headline" (text -> image only)
    eval_seed: int = 10_000  # first test seed (scene i uses eval_seed + i)


# What the demo evaluates (docs/evaluation.md): the headline pairing on every task with the swap control,
# speech with the swap control on the families, goal images and demo videos on the families.
EVALS = (("text:image", "all", True), ("audio:image", "families", True),
         ("image_goal:image,video_demo:image", "families", False))
HEADLINE = EVALS[:1]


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


def speech_dir(cfg: DemoConfig) -> Path:
    """Where the demo's `fit-speech` stage writes the speech encoder (and its encoders.yaml)."""
    return Path(cfg.out) / "speech"


def encoders_spec(cfg: DemoConfig) -> str:
    """The `--encoders` every stage after the speech fit uses: its encoder config, or the builtin preset."""
    return str(speech_dir(cfg) / "encoders.yaml") if cfg.speech_encoder else "builtin"


def seed_folder(cfg: DemoConfig, seed: int) -> Path:
    """Where the models trained at `seed` live: the demo's folder for the first seed, seeds/<seed>/ after."""
    return Path(cfg.out) if seed == cfg.seed else Path(cfg.out) / "seeds" / str(seed)


def build_stages(cfg: DemoConfig) -> list[Stage]:
    out = Path(cfg.out)
    rec, ds, ev = out / "recordings", out / "dataset", out / "eval"
    speech, encoders = speech_dir(cfg), encoders_spec(cfg)
    recipe = REPO / "datasets" / "metaworld-any" / "recipe.yaml"
    w = str(cfg.workers)

    def train(run_dir: Path, seed: int, *extra: str) -> None:
        _cli("train", "--dataset", str(ds), "--out", str(run_dir), "--encoders", encoders, "--seed", str(seed),
             "--threads", "1", *(["--steps", str(cfg.train_steps)] if cfg.train_steps else []), *extra,
             *(["--resume"] if (run_dir / "config.yaml").exists() else []), procs=cfg.train_procs)

    def train_controls(seed: int) -> None:
        from any2policy.eval.controls import ControlConfig, train_control

        ctl = seed_folder(cfg, seed) / "controls"
        if not (ctl / "blind" / "control.json").exists():
            train_control(ds, ctl / "blind", ControlConfig(kind="blind", steps=cfg.control_steps, seed=seed), encoders)
        if cfg.instruction_blind:  # the same architecture and recipe, every instruction masked
            train(ctl / "instruction-blind-any2policy", seed, "--instructions", "")

    def evaluate(seed: int) -> None:
        # Every seed logs into the one episodes.jsonl; its records carry the training seed (read from the
        # run's config.yaml / control.json), which is the bootstrap's upper level.
        run, ctl = seed_folder(cfg, seed) / "run", seed_folder(cfg, seed) / "controls"
        families = ",".join(f for f in ("reach-colors", "push-colors") if f in _families(ds))
        common = ["--dataset", str(ds), "--workers", w, "--out", str(ev), "--seed", str(cfg.eval_seed),
                  "--episodes", str(cfg.scenes), "--no-report"]
        policies = [(ctl / "blind", "blind", "text:image", False)]
        if cfg.instruction_blind:
            policies.append((ctl / "instruction-blind-any2policy", "instruction-blind-any2policy", "text:image", True))
        for folder, label, pairs, swap in policies:
            _cli("eval", "--policy", str(folder), "--pairs", pairs, "--label", label, *common,
                 *(["--swap"] if swap and families else []))
        for pairs, tasks, swap in EVALS if seed == cfg.seed and cfg.evals == "all" else HEADLINE:
            if tasks == "families" and not families:
                continue
            _cli("eval", "--policy", str(run), "--pairs", pairs, "--label", "any2policy", *common,
                 *(["--tasks", families] if tasks == "families" else []), *(["--swap"] if swap and families else []))

    def per_seed(seed: int) -> list[Stage]:
        """Train the model and its controls at `seed`, then evaluate them (stage names get `@seed` after the
        first seed, so a finished seed is skipped on resume)."""
        tag, folder = ("" if seed == cfg.seed else f"@{seed}"), seed_folder(cfg, seed)
        run, ctl = folder / "run", folder / "controls"
        return [
            Stage(f"train{tag}", f"train Any2Policy on all modalities (the library's default recipe), seed {seed}",
                  lambda: train(run, seed), [run / "pretrained_model"]),
            Stage(f"controls{tag}", "train the blind control (state only)"
                  + (" and the instruction-blind Any2Policy" if cfg.instruction_blind else "") + f", seed {seed}",
                  lambda: train_controls(seed), [ctl / "blind" / "control.json"]
                  + ([ctl / "instruction-blind-any2policy" / "pretrained_model"] if cfg.instruction_blind else [])),
            Stage(f"eval{tag}", f"evaluate seed {seed} in MuJoCo on {cfg.scenes} test scenes per task, every goal "
                  "asked on each (" + ("text / speech / goal image / demo video -> image"
                                       if seed == cfg.seed and cfg.evals == "all" else "text -> image")
                  + ", the swap control, the controls)", lambda: evaluate(seed), [ev / "episodes.jsonl"]),
        ]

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
        *[st for k in range(cfg.train_seeds) for st in per_seed(cfg.seed + k)],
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


def _families(ds: Path) -> set[str]:
    """The multi-goal families whose goals the dataset holds (task names `<base>-<goal>` of a suite family)."""
    from any2policy.encoders.assets import dataset_tasks
    from any2policy.envs.tasks import TASKS

    return {TASKS[t].family for t in dataset_tasks(ds) if t in TASKS and TASKS[t].family_spec is not None}


def _rate(recs) -> str:
    from any2policy.eval.stats import success_interval

    if not recs:
        return "not run"
    i = success_interval(recs)
    return f"{100 * i.estimate:.0f} % [{100 * i.low:.0f}, {100 * i.high:.0f}] of {len(recs)}"


def instruction_lines(records, policy: str = "any2policy") -> list[str]:
    """The figures the demo is judged by (docs/evaluation.md), for `policy` and its controls: per family and
    pairing the success rate with its bootstrap interval over scenes, how often the first target reached
    was the named one, and the swap gap (own minus a sibling's instruction, same scenes); then the stock
    tasks and the controls on the same scenes."""
    from collections import Counter

    from any2policy.eval.report import own, swap_gaps

    recs = own(records)
    gaps = swap_gaps(records)
    lines = []
    pairings = sorted({r.pairing for r in recs if r.policy == policy}, key=lambda p: (p != "text:image", p))
    for label in [policy] + [p for p in ("instruction-blind-any2policy", "blind") if any(r.policy == p for r in recs)]:
        for pairing in pairings if label == policy else ["text:image"]:
            mine = [r for r in recs if r.policy == label and r.pairing == pairing]
            for fam in sorted({r.family for r in mine if r.family}):
                fr = [r for r in mine if r.family == fam]
                first = Counter(r.extra.get("first_target", "none") for r in fr)
                reached = first["named"] + first["another"]
                gap = gaps.get((label, pairing, f"family:{fam}"))
                swap = (f"; swap gap {100 * gap.gap.estimate:+.0f} [{100 * gap.gap.low:+.0f}, {100 * gap.gap.high:+.0f}] "
                        f"points on {gap.pairs}") if gap is not None else ""
                lines.append(f"  {label:<28} {pairing:<18} {fam:<14} success {_rate(fr)}; first target named "
                             f"{first['named']}/{reached}{swap}")
            stock = [r for r in mine if not r.family]
            if stock:
                lines.append(f"  {label:<28} {pairing:<18} {'stock tasks':<14} success {_rate(stock)}")
    return lines + paired_lines(recs, policy)


def paired_lines(records, policy: str = "any2policy", pairing: str = "text:image") -> list[str]:
    """`policy` minus each control on the same (training seed, task, test seed) episodes, per family and on
    the stock tasks: the A/B a reviewer reads, with its bootstrap interval (seeds, then scenes)."""
    from any2policy.eval.stats import paired_difference

    mine = [r for r in records if r.policy == policy and r.pairing == pairing and r.condition == "own"]
    lines = []
    for control in ("instruction-blind-any2policy", "blind"):
        theirs = [r for r in records if r.policy == control and r.condition == "own"]
        if not theirs:
            continue
        for scope in sorted({r.family for r in mine if r.family}) + ["stock tasks"]:
            a = [r for r in mine if (r.family or "stock tasks") == scope]
            d = paired_difference(a, theirs)
            if d is not None:
                lines.append(f"  {policy} minus {control:<28} {pairing:<10} {scope:<14} {100 * d.estimate:+.0f} "
                             f"[{100 * d.low:+.0f}, {100 * d.high:+.0f}] points on {d.n} paired episodes")
    return lines


def _final_report(cfg: DemoConfig, seconds: float) -> int:
    from any2policy.eval.records import read_records
    from any2policy.eval.report import summary_lines, write_report

    out = Path(cfg.out)
    ev = out / "eval"
    records = read_records([ev / "episodes.jsonl"])
    paths = write_report(records, ev, title="any2policy demo: evaluation of the small simulated suite")
    print("\n".join(summary_lines(records)))
    seeds = sorted({r.train_seed for r in records})
    print(f"\nInstruction following ({cfg.scenes} test scenes per task, every goal of a family asked on each; "
          f"training seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))}; [95 % bootstrap interval over "
          + ("training seeds, then scenes]):" if len(seeds) > 1 else "scenes]):"))
    print("\n".join(instruction_lines(records)))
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
                   help="multi-goal training scenes shared by a family's goals or per goal (default: %(default)s)")
    p.add_argument("--workers", type=int, default=d.workers, help="worker processes (default: %(default)s)")
    p.add_argument("--train-steps", type=int, default=d.train_steps,
                   help="Any2Policy steps (default: the library's, 0)")
    p.add_argument("--control-steps", type=int, default=d.control_steps, help="steps of the blind control (default: %(default)s)")
    p.add_argument("--scenes", type=int, default=d.scenes, help="test scenes per task (default: %(default)s)")
    p.add_argument("--instruction-blind", action="store_true",
                   help="also train and evaluate the instruction-blind Any2Policy control (about 12 more minutes)")
    p.add_argument("--seed", type=int, default=d.seed,
                   help="seed for recording and the first training seed (default: %(default)s)")
    p.add_argument("--train-seeds", type=int, default=d.train_seeds,
                   help="train the model and its controls at this many seeds (seed, seed+1, ...) and pool them; "
                        "seeds after the first are evaluated on text -> image only (default: %(default)s)")
    p.add_argument("--eval-seed", type=int, default=d.eval_seed,
                   help="first test seed, scene i uses it + i (default: %(default)s; docs/evaluation.md says which "
                        "seeds were looked at while developing)")
    p.add_argument("--evals", choices=("all", "headline"), default=d.evals,
                   help="the first seed's pairings: all the demo's or text -> image only (default: %(default)s)")
    p.add_argument("--no-speech-encoder", dest="speech_encoder", action="store_false",
                   help="encode speech with the seeded log-mel conv instead of fitting the speech encoder")
    p.add_argument("--train-procs", type=int, default=d.train_procs,
                   help="torchrun processes for training, one per core (default: %(default)s)")


def run(args) -> int:
    cfg = DemoConfig(out=args.out, size=args.size, record_episodes=args.record_episodes,
                     train_layouts=args.train_layouts, workers=args.workers, train_steps=args.train_steps,
                     control_steps=args.control_steps, scenes=args.scenes, instruction_blind=args.instruction_blind,
                     seed=args.seed, train_procs=args.train_procs, speech_encoder=args.speech_encoder,
                     train_seeds=args.train_seeds, evals=args.evals, eval_seed=args.eval_seed)
    if min(cfg.workers, cfg.scenes, cfg.train_procs, cfg.train_seeds) < 1 or cfg.train_steps < 0:
        raise ConfigError("--workers, --scenes, --train-procs and --train-seeds must be >= 1, --train-steps >= 0")
    return run_demo(cfg)


COMMANDS = {"demo": (add_arguments, run)}
