"""The paper's tables on the simulated suite: Any2Policy vs modality-specific models (Table 1), vs the
no-alignment ablation (Table 2), the alignment readings, LeRobot ACT on the same dataset, modality
combinations (Table 4), and the controls that say what a success rate is worth.

    .venv/bin/python benchmarks/paper_tables.py --size tiny  --out runs/paper_tables_tiny    # smoke, 69 min on 2 cores (3e466a8)
    .venv/bin/python benchmarks/paper_tables.py --size small --out runs/paper_tables_small   # hours on 2 cores
    .venv/bin/python benchmarks/paper_tables.py --size paper --out runs/paper_tables         # days on 2 cores (3 seeds)
    .venv/bin/python benchmarks/paper_tables.py --size small --report-only   # the tables of a run in progress

Every model is multi-task (one policy for every task of the suite), trained on the same converted
dataset with the same steps, batch, optimiser preset and training seeds (3 for `small` and `paper`: the
seed alone moves a model by more than most differences measured here), and evaluated through the same
harness on the same test seeds. Each trained model and each evaluation is a resumable stage (markers under
OUT/stages): rerun the same command after an interruption. The result is OUT/paper_tables.md (+ .csv,
plots), with the wall time of every run and a plain statement of where the numbers agree with the
paper's three claims and where they do not.

A run on this CPU outlives its machine (a `small` run is ~40 core-hours; a machine's folders do not
survive it). `--record DIR` keeps the run's results - stage markers, per-episode logs, tables and a
fingerprint of the dataset - in DIR, a folder the repository commits (docs/records/). A later run with the
same `--record` on a fresh machine records and converts the dataset again, refuses to go on when its
fingerprint differs, and trains only the models the record has not evaluated yet.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from any2policy.common.errors import Any2PolicyError
from any2policy.common.io import atomic_write_json, atomic_write_text
from any2policy.demo import Stage, _cli
from any2policy.eval.pairings import Pairing, parse_pairings
from any2policy.eval.records import drop_records, read_records
from any2policy.policy.configuration_any2policy import Any2PolicyConfig


@dataclass
class Size:
    """One point on the cost knob."""

    suite: str  # record-sim --size
    steps: int  # optimiser steps of EVERY model (same for all: the paper fixes training steps)
    episodes: int  # test episodes per task x pairing
    control_steps: int  # steps of each control MLP
    act_steps: int  # lerobot-train steps for ACT (same sample budget as ours at its batch size)
    # Training seeds per model. One seed is not a measurement here: the demo's recipe scored 43, 82 and
    # 58 of 216 at training seeds 0, 1, 2 (docs/notebook.md, 2026-12-17, a0b1354), more than any A/B it
    # decided.
    train_seeds: int = 3
    # Further `lerobot-train` flags per LeRobot policy type (they win over the defaults below).
    lerobot_flags: dict[str, tuple[str, ...]] = field(default_factory=dict)


# LeRobot's models at a size two CPU cores train in the run's 3000 steps (~2-3 s a step, docs/notebook.md,
# 2026-12-18, a347bc2). Library defaults are 52 M (ACT: ~40 s a step here, ~20 h a seed) and 260 M parameters
# (Diffusion). ACT's chunk of 100 actions is also 3x longer than an episode of this suite (~30 steps at
# 20 fps); 8 is the chunk our policy predicts. The `paper` size keeps LeRobot's defaults (a GPU's job).
CPU_LEROBOT = {
    "act": ("--policy.dim_model=256", "--policy.dim_feedforward=1024", "--policy.n_encoder_layers=2",
            "--policy.n_vae_encoder_layers=2", "--policy.chunk_size=8", "--policy.n_action_steps=8"),
    "diffusion": ("--policy.down_dims=[64,128,256]",),
}
SIZES = {
    "tiny": Size("tiny", steps=300, episodes=2, control_steps=500, act_steps=300, train_seeds=1,
                 lerobot_flags=CPU_LEROBOT),
    "small": Size("small", steps=3000, episodes=5, control_steps=3000, act_steps=3000, lerobot_flags=CPU_LEROBOT),
    "paper": Size("paper", steps=20000, episodes=10, control_steps=5000, act_steps=20000),
}
# The readings of the paper's alignment sentence (docs/policy.md) trained as models of their own: all but
# the policy's default, which IS the any2policy model (same config, same seed: a347bc2 trained
# alignment-a beside it and got the same 40 of 180 successes, episode for episode).
ALIGNMENTS = tuple(r for r in ("a", "b", "c") if r != Any2PolicyConfig().alignment)
# The goal-head row: Any2Policy plus a head trained on the simulator's target position (labels a real rig
# rarely has, so its own row), goals relabelled across each family scene, and the head's estimate fed to
# the actions as a teacher-forced goal token (docs/notebook.md, 2026-12-18, ccd1cf1).
# The privileged goal-head row: the default recipe's goal head, but labelled with the simulator's target
# position (which no real rig records) instead of the hindsight points from the robot's own log.
GOAL_HEAD_PRESET = "privileged-goal"  # any2policy/presets/privileged-goal.yaml: the goal from the simulator
BATCH = 64
DATA_STAGES = ("record", "convert", "speech", "cache")  # the dataset every model trains on, in order


def _train(ds: Path, out: Path, steps: int, seed: int, config: Path, encoders: str, *extra: str, procs: int = 2) -> None:
    # Data parallel over the cores with one thread each, as the demo trains: one process with one thread
    # (what the stage environment's OMP_NUM_THREADS=1 gives) left a core idle and took twice as long.
    _cli("train", "--dataset", str(ds), "--out", str(out), "--steps", str(steps), "--batch-size", str(BATCH),
         "--preset", "sim", "--seed", str(seed), "--config", str(config), "--encoders", encoders, "--threads", "1",
         "--resume", *extra, procs=procs)


# Features LeRobot's image policies cannot take: a bool mask is normalised like robot state (it crashes
# the normaliser), a point cloud would be too, and a 1-channel depth video breaks ACT's ResNet stem.
NOT_FOR_LEROBOT = ["observation.pointcloud", "observation.pointcloud_mask", "observation.images.scene_depth"]


def lerobot_view(ds: Path) -> Path:
    """The converted dataset minus the features above, written by lerobot's own `lerobot-edit-dataset`."""
    view = ds.parent / f"{ds.name}-lerobot"
    if (view / "meta" / "info.json").exists():
        return view
    cmd = [str(Path(sys.executable).parent / "lerobot-edit-dataset"), f"--repo_id=local/{ds.name}", f"--root={ds}",
           f"--new_repo_id=local/{view.name}", f"--new_root={view}", "--operation.type=remove_feature",
           f"--operation.feature_names={NOT_FOR_LEROBOT}"]
    print("$", " ".join(cmd), flush=True)
    if subprocess.run(cmd, env={**os.environ, "HF_HUB_OFFLINE": "1"}, check=False).returncode != 0:
        raise RuntimeError("lerobot-edit-dataset failed")
    return view


def _train_episodes(ds: Path) -> list[int]:
    from any2policy.encoders.dataset import episode_splits

    return sorted(e for e, split in episode_splits(ds).items() if split == "train")


def _lerobot_last_step(out: Path) -> int:
    """The step of `lerobot-train`'s last checkpoint in `out` (its `checkpoints/last` link), 0 if none."""
    last = out / "checkpoints" / "last"
    cfg = last / "pretrained_model" / "train_config.json"
    return int(last.resolve().name) if cfg.is_file() and last.resolve().name.isdigit() else 0


def _lerobot_train(ds: Path, out: Path, policy: str, steps: int, seed: int, *overrides: str,
                   save_every: int = 500) -> None:
    """LeRobot's own trainer on the same converted dataset and train episodes (offline: no pretrained backbone).

    `overrides`: further `lerobot-train` flags (they come last, so they win), e.g. a smaller model.
    A checkpoint every `save_every` steps: a run stopped part-way (hours on CPU) resumes from its last
    one through lerobot's own `--resume`, with the same flags."""
    view = lerobot_view(ds)
    cmd = [str(Path(sys.executable).parent / "lerobot-train"), f"--dataset.repo_id=local/{view.name}",
           f"--dataset.root={view}", f"--dataset.episodes={_train_episodes(ds)}", f"--policy.type={policy}",
           "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false", f"--steps={steps}",
           f"--batch_size={BATCH if policy == 'act' else 32}", f"--save_freq={min(save_every, steps)}",
           f"--output_dir={out}", f"--seed={seed}", "--num_workers=0"]
    if policy in ("act", "diffusion"):  # both default to torchvision's ImageNet ResNet-18: a download
        cmd.append("--policy.pretrained_backbone_weights=null")
    cmd += overrides
    if (done := _lerobot_last_step(out)) > 0:
        # lerobot reads the run's saved config; the same flags are passed again so nothing differs
        print(f"    resuming {out} from its step-{done} checkpoint", flush=True)
        cmd += [f"--config_path={out / 'checkpoints' / 'last' / 'pretrained_model' / 'train_config.json'}",
                "--resume=true"]
    elif out.exists():
        shutil.rmtree(out)  # lerobot-train refuses an existing output dir; this one has no checkpoint to keep
    print("$", " ".join(cmd), flush=True)
    if subprocess.run(cmd, env={**os.environ, "HF_HUB_OFFLINE": "1"}, check=False).returncode != 0:
        raise RuntimeError(f"lerobot-train --policy.type={policy} failed")
    last = (out / "checkpoints" / "last").resolve().name  # finished: the earlier checkpoints (~200 MB each) go
    for d in (out / "checkpoints").iterdir():
        if d.name.isdigit() and d.name != last:
            shutil.rmtree(d)


def train_seeds(size: Size, seed: int) -> list[int]:
    """The training seeds of every model: `seed`, `seed` + 1, ... (`size.train_seeds` of them)."""
    return [seed + k for k in range(size.train_seeds)]


def eval_log(out: Path, seed: int) -> Path:
    """The per-episode log of the models trained with `seed` (one log per training seed)."""
    return out / "eval" / f"seed-{seed}" / "episodes.jsonl"


def model_labels() -> list[str]:
    """Every trained model's label, in the order they are trained: the ones that decide a claim first
    (Table 1's two sides, Table 2's ablation), so an interrupted run has answered the most it can."""
    single = [p.name for p in parse_pairings("table1")]
    return ["any2policy", "no-alignment", *(f"modality-specific[{p}]" for p in single),
            *(f"alignment-{a}" for a in ALIGNMENTS), "goal-head", "lerobot-act", "lerobot-diffusion"]


def select_models(spec: str) -> list[str]:
    """`--models` -> labels: comma-separated labels or label prefixes (`modality-specific` = all 12)."""
    labels = model_labels()
    if not spec or spec == "all":
        return labels
    chosen = []
    for want in (w.strip() for w in spec.split(",") if w.strip()):
        hits = [lab for lab in labels if lab == want or lab.startswith(want.rstrip("[") + "[")
                or (want == "alignment" and lab.startswith("alignment-"))]
        if not hits:
            raise SystemExit(f"--models: unknown model {want!r}; choose from {', '.join(labels)}")
        chosen += [h for h in hits if h not in chosen]
    return [lab for lab in labels if lab in chosen]


def build_stages(size: Size, out: Path, workers: int, seed: int,
                 models: list[str] | None = None) -> tuple[list[Stage], dict]:
    """Data stages, the two controls, then per training seed and model (see :func:`model_labels`) its
    training stage followed at once by its evaluation, so every finished model is in the tables even
    when the run is stopped before the end.

    Returns the stages and ``{label: ([(training seed, policy folder), ...], pairings)}``. The models of
    training seed s live in ``OUT/models/seed-s/`` and log to :func:`eval_log`; so do the controls of seed s
    (``OUT/controls/`` for the first seed, ``OUT/controls/seed-s/`` after).
    """
    from any2policy.demo import DemoConfig, encoders_spec
    from any2policy.demo import build_stages as demo_stages

    demo = DemoConfig(out=str(out), size=size.suite, workers=workers, train_steps=size.steps,
                      control_steps=size.control_steps, seed=seed)
    base = {s.name: s for s in demo_stages(demo)}
    stages = [base[name] for name in DATA_STAGES if name in base]
    ds = out / "dataset"
    # Every model starts from the demo's policy config (all modalities, CPU-sized); the flags below only
    # narrow the modalities (modality-specific) or swap the alignment (Table 2).
    config = out / "policy.yaml"
    evals: dict[str, tuple[list[tuple[int, Path]], str]] = {}
    family_pairs = "text:image,audio:image,image_goal:image,video_demo:image"
    wanted = set(models or model_labels())

    def add_eval(label: str, s: int, folder: Path, pairs: str, needs: str = "") -> None:
        evals.setdefault(label, ([], pairs))[0].append((s, folder))
        log_label = "modality-specific" if label.startswith("modality-specific") else label
        log = eval_log(out, s)

        def run_eval() -> None:
            _cli("eval", "--policy", str(folder), "--pairs", pairs, "--episodes", str(size.episodes),
                 "--workers", str(workers), "--out", str(log.parent), "--seed", "10000", "--dataset", str(ds),
                 "--label", log_label, "--no-report")

        def clear() -> None:  # the model was trained again: its old episodes must not count as done
            names = {p.name for p in parse_pairings(pairs)}
            n = drop_records(log, lambda r: r.policy == log_label and r.pairing in names)
            print(f"    {label} was trained again: {n} episodes of the earlier model removed from {log}", flush=True)
        stages.append(Stage(f"eval-{label}@s{s}", f"evaluate {label} (seed {s}) on {pairs}", run_eval, [log],
                            needs=needs, clear=clear))

    # The controls first: cheap, and every margin in the tables is measured against them. Like every model
    # they are trained at every training seed (a margin pairs on the training seed, and a control's seed
    # moves it too); the first seed's keep the folder and stage name earlier records used.
    seeds = train_seeds(size, seed)
    from any2policy.eval.controls import KINDS

    def train_controls(s: int, folder: Path) -> None:
        from any2policy.eval.controls import ControlConfig, train_control

        for kind in KINDS:
            if not (folder / kind / "control.json").exists():
                train_control(ds, folder / kind, ControlConfig(kind=kind, steps=size.control_steps, seed=s),
                              encoders_spec(demo))

    for s in seeds:
        folder, name = (out / "controls", "controls") if s == seeds[0] else (out / "controls" / f"seed-{s}", f"controls@s{s}")
        stages.append(Stage(name, f"train the blind and instruction-blind controls (seed {s})",
                            lambda s=s, f=folder: train_controls(s, f),
                            [folder / kind / "control.json" for kind in KINDS]))
        for kind in KINDS:  # trained again (a fresh machine): its old episodes go
            add_eval(kind, s, folder / kind, "text:image", needs=name)

    # Every row at the first training seed before any second seed (a stopped run has the whole table once);
    # then our further seeds, LeRobot's last: CPU-sized, each of its models still takes ~2-3 h to train here.
    ours = [lab for lab in model_labels() if lab in wanted and not lab.startswith("lerobot-")]
    lerobot = [lab for lab in model_labels() if lab in wanted and lab.startswith("lerobot-")]
    plan = [(seeds[0], lab) for lab in ours + lerobot] + [(s, lab) for s in seeds[1:] for lab in ours] \
        + [(s, lab) for s in seeds[1:] for lab in lerobot]
    def train(folder: Path, s: int, *extra: str, policy_extra: str = "", preset: str = "") -> None:
        """The library's default recipe (what the demo trains), plus the row's own policy fields, or a
        bundled preset (any2policy/presets) in its place."""
        from any2policy.presets import resolve_config

        if preset:
            cfg = resolve_config(preset)
        else:
            cfg = config.with_name(f"policy-{folder.name}.yaml") if policy_extra else config
            atomic_write_text(cfg, ("policy:\n" + policy_extra) if policy_extra else "{}\n")
        _train(ds, folder, size.steps, s, cfg, encoders_spec(demo), *extra, procs=demo.train_procs)

    for s, label in plan:
        mdir = out / "models" / f"seed-{s}"
        if label == "any2policy":
            folder, pairs = mdir / label, "all"
            fn = lambda f=folder, s=s: train(f, s)
        elif label == "goal-head":
            folder, pairs = mdir / label, family_pairs
            fn = lambda f=folder, s=s: train(f, s, preset=GOAL_HEAD_PRESET)
        elif label.startswith("modality-specific["):
            pname = label[len("modality-specific["):-1]
            p = Pairing.parse(pname)
            folder, pairs = mdir / f"specific-{pname.replace(':', '__')}", pname
            # the robot state stays: Any2Policy always has it, so the comparison is about modalities
            fn = lambda f=folder, p=p, s=s: train(f, s, "--instructions", ",".join(p.instructions),
                                                  "--observations", ",".join((*p.observations, "state")))
        elif label == "no-alignment" or label.startswith("alignment-"):
            reading = "none" if label == "no-alignment" else label.split("-", 1)[1]
            folder = mdir / f"alignment-{reading}"
            pairs = "table1" if reading == "none" else family_pairs
            fn = lambda f=folder, r=reading, s=s: train(f, s, "--alignment", r)
        else:  # lerobot-act / lerobot-diffusion
            kind = label.split("-", 1)[1]
            folder, pairs = mdir / label, "text:image"
            fn = lambda f=folder, k=kind, s=s: _lerobot_train(ds, f, k, size.act_steps, s, *size.lerobot_flags.get(k, ()))
        stages.append(Stage(f"train-{label}@s{s}", f"train {label} (seed {s})", fn, [folder]))
        # a failed training leaves its last checkpoint's model behind: evaluating it would log a half-trained
        # model under the finished one's name
        add_eval(label, s, folder, pairs, needs=stages[-1].name)
    return stages, evals


def seed_table(out: Path, seeds: list[int]) -> str:
    """Success of each model at each training seed (all its pairings pooled; stock / multi-goal split):
    how far apart the seeds are is the yardstick for every difference in the tables above."""

    counts: dict[tuple[str, int, str], list[int]] = {}
    for s in seeds:
        if not eval_log(out, s).is_file():
            continue
        for r in read_records([eval_log(out, s)]):
            for scope in ("all", r.group):
                c = counts.setdefault((r.policy, s, scope), [0, 0])
                c[0] += bool(r.success)
                c[1] += 1
    policies = sorted({k[0] for k in counts})
    lines = ["## Training seeds", "", ("Successes / episodes of each model per training seed, all its pairings "
                                       "pooled (stock tasks; multi-goal families). The tables above pool the seeds."), "",
             "| model | " + " | ".join(f"seed {s}" for s in seeds) + " |", "|---|" + "---|" * len(seeds)]
    for pol in policies:
        cells = []
        for s in seeds:
            a, st, mg = (counts.get((pol, s, k)) for k in ("all", "stock", "multi-goal"))
            cells.append("-" if not a else f"{a[0]}/{a[1]} ({st[0] if st else 0}/{st[1] if st else 0}; "
                                           f"{mg[0] if mg else 0}/{mg[1] if mg else 0})")
        lines.append(f"| {pol} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


HEARTBEAT_S = 30.0  # how often a running stage's seconds so far are saved (a kill loses at most this)


class _StageClock:
    """Wall seconds of one stage over every invocation: the run spans restarts, and a stage killed part-way
    (a 3-hour training, an evaluation that resumes per episode) used to report only its last piece.

    While the stage runs, its seconds so far (earlier invocations + this one) are saved to
    ``stages/<name>.partial.json`` every HEARTBEAT_S; the next invocation starts from them."""

    @staticmethod
    def partial(marks: Path, name: str) -> Path:
        """Where a stage's seconds so far are kept."""
        return marks / f"{name}.partial.json"

    @classmethod
    def saved(cls, marks: Path, name: str) -> float | None:
        """The seconds an unfinished stage ran so far, None if it never started."""
        path = cls.partial(marks, name)
        return float(json.loads(path.read_text())["seconds"]) if path.exists() else None

    def __init__(self, marks: Path, name: str):
        import threading

        self.path = self.partial(marks, name)
        self.earlier = self.saved(marks, name) or 0.0
        self.t0 = time.perf_counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)
        self._thread.start()

    @property
    def seconds(self) -> float:
        return self.earlier + time.perf_counter() - self.t0

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            self.save()

    def save(self) -> None:
        atomic_write_json(self.path, {"seconds": round(self.seconds, 1)})

    def stop(self, finished: bool) -> float:
        """Stop beating; a finished stage's partial record goes (its mark holds the total)."""
        self._stop.set()
        self._thread.join()
        total = round(self.seconds, 1)
        if finished:
            self.path.unlink(missing_ok=True)
        else:
            self.save()
        return total


# What a record keeps (paths relative to OUT): small text files. Models and data are rebuilt, not kept.
RECORD_GLOBS = ("stages/controls.json", "stages/train-*.json", "stages/eval-*.json", "eval/seed-*/episodes.jsonl",
                "eval/seed-*/eval_config_*.json", "paper_tables.md", "eval/results.md", "eval/results.csv",
                "dataset_fingerprint.json")
FINGERPRINT = "dataset_fingerprint.json"


def dataset_fingerprint(ds: Path) -> str:
    """sha256 over every frame's episode, frame index, action and robot state and the task strings of a
    converted dataset: what a policy trained on it learns from. Values, not file bytes (a parquet file
    names the library version that wrote it)."""
    import numpy as np
    import pyarrow.parquet as pq

    h = hashlib.sha256()
    files = sorted((ds / "data").rglob("*.parquet"))
    if not files:
        raise Any2PolicyError(f"{ds}: no data/*.parquet to fingerprint (was the dataset converted?)")
    for f in files:
        table = pq.read_table(f, columns=["episode_index", "frame_index", "action", "observation.state"])
        for col in table.column_names:
            h.update(col.encode())
            h.update(np.asarray(table[col].to_pylist(), np.float64).tobytes())
    tasks = pq.read_table(ds / "meta" / "tasks.parquet").to_pylist()
    h.update(json.dumps(tasks, sort_keys=True, default=str).encode())
    return h.hexdigest()


def check_fingerprint(ds: Path, out: Path, record: Path | None) -> str:
    """Fingerprint OUT's dataset; raise when the record's episodes were logged on another dataset."""
    fp = dataset_fingerprint(ds)
    for where in (out, record):
        path = where / FINGERPRINT if where is not None else None
        if path is not None and path.is_file() and (kept := json.loads(path.read_text())["sha256"]) != fp:
            raise Any2PolicyError(
                f"{ds}: dataset fingerprint {fp[:12]} differs from {path}'s {kept[:12]}: the episodes logged "
                f"there come from another dataset (another commit's recorder or converter?). Start a new --record "
                f"folder, or run from the commit that recorded it.")
    atomic_write_json(out / FINGERPRINT, {"sha256": fp, "dataset": ds.name})
    return fp


def _record_files(root: Path) -> list[Path]:
    """The record's files under `root` (relative); a stage's partial clock is the machine's own, not kept."""
    return sorted({p.relative_to(root) for g in RECORD_GLOBS for p in root.glob(g)
                   if p.is_file() and not p.name.endswith(".partial.json")})


def _lines(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if ln.strip()]


IMPORTED = "stages/from-record.json"  # names of the stages whose markers came from a record


def _imported(out: Path) -> set[str]:
    """The stages of OUT whose markers came from a record (:data:`IMPORTED`)."""
    return set(json.loads((out / IMPORTED).read_text())) if (out / IMPORTED).is_file() else set()


def _for_the_reader(rel: Path) -> bool:
    """Evaluation settings: kept in the record for the reader, never copied back (they name the machine's
    paths; an evaluation the record did not finish is cleared and rerun with its model trained again)."""
    return rel.name.startswith("eval_config_")


def import_record(record: Path, out: Path) -> int:
    """Copy into OUT the record's files OUT lacks; returns how many were copied.

    OUT's own files are newer (the run writes there first and exports after every stage). An episode log
    both hold must be one the other continues (the record's lines a prefix of OUT's, or the reverse:
    the longer is kept); two logs that differ otherwise came from two runs, and merging them would mix
    models, so it stops. The stage markers copied are listed in OUT/stages/from-record.json
    (see :func:`run_stages`)."""
    copied = []
    for rel in _record_files(record) if record.is_dir() else []:
        if _for_the_reader(rel):
            continue
        theirs, ours = record / rel, out / rel
        if ours.exists() and rel.name == "episodes.jsonl":
            a, b = _lines(theirs), _lines(ours)
            if b[:len(a)] == a:
                continue  # OUT continues the record
            if a[:len(b)] != b:
                raise Any2PolicyError(
                    f"{ours} and the record's {theirs} hold different episodes (two runs): continue in one of "
                    f"them - delete {out} to continue from the record, or give another --record folder")
        elif ours.exists():
            continue
        ours.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(ours, theirs.read_text())
        copied.append(rel)
    marks = [rel.stem for rel in copied if rel.parent == Path("stages")]
    if marks:
        atomic_write_json(out / IMPORTED, sorted(_imported(out) | set(marks)))
    return len(copied)


def export_record(out: Path, record: Path) -> None:
    """Make the record folder mirror OUT's record files (each written atomically): new and changed files
    are copied, and a file OUT no longer has goes (a marker removed because its model is trained again)."""
    mine = _record_files(out)
    for rel in mine:
        (record / rel).parent.mkdir(parents=True, exist_ok=True)
        text = (out / rel).read_text()
        if not (record / rel).is_file() or (record / rel).read_text() != text:
            atomic_write_text(record / rel, text)
    for rel in set(_record_files(record)) - set(mine) if record.is_dir() else ():
        if not _for_the_reader(rel):  # never imported, so its absence here is no removal
            (record / rel).unlink()


def run_stages(stages: list[Stage], out: Path, keep_going: bool,
               after_each: Callable[[], None] | None = None, number: tuple[int, int] = (0, 0)) -> dict[str, dict]:
    """Run unfinished stages; a failing model (e.g. Diffusion not training) is reported, not fatal.
    A stage's `seconds` add up every invocation it took (see `_StageClock`). `after_each` runs after
    every stage that ran (e.g. :func:`export_record`). `number`: (stages before these, stages in all), for
    the progress lines of a plan run in parts.

    A finished stage is skipped when its outputs exist. A stage whose marker came from a record
    (:func:`import_record`) is skipped without them when a finished later stage needs it: a model whose
    evaluation the record holds is not trained again because its checkpoint stayed on another machine.
    On the machine that trained it, deleting a model's folder still trains it again."""
    marks, status, ran = out / "stages", {}, set()

    def finished(st: Stage) -> bool:
        return (marks / f"{st.name}.json").exists() and all(p.exists() for p in st.outputs)

    imported = _imported(out)
    used = {st.needs for st in stages if st.needs in imported and finished(st)}
    total = number[1] or len(stages)
    for i, st in enumerate(stages, number[0] + 1):
        mark = marks / f"{st.name}.json"
        if st.needs in ran and st.clear:  # what it needs was redone: its own earlier output is stale
            mark.unlink(missing_ok=True)
            _StageClock.partial(marks, st.name).unlink(missing_ok=True)
            st.clear()
        if finished(st) or (st.name in used and mark.exists()):
            status[st.name] = json.loads(mark.read_text())
            print(f"[{i}/{total}] {st.name}: done earlier ({status[st.name]['seconds']:.0f} s)", flush=True)
            continue
        if st.needs and not status.get(st.needs, {}).get("ok"):
            status[st.name] = {"stage": st.name, "seconds": 0.0, "ok": False, "error": f"skipped: {st.needs} did not finish"}
            print(f"[{i}/{total}] {st.name}: skipped, {st.needs} did not finish", flush=True)
            continue
        print(f"[{i}/{total}] {st.describe} ...", flush=True)
        marks.mkdir(parents=True, exist_ok=True)
        if st.name in imported:  # run here now: from now on its marker is this machine's own
            imported.discard(st.name)
            atomic_write_json(out / IMPORTED, sorted(imported))
        clock = _StageClock(marks, st.name)
        try:
            ran.add(st.name)
            st.run()
            status[st.name] = {"stage": st.name, "seconds": clock.stop(finished=True), "ok": True}
            atomic_write_json(mark, status[st.name])
        except BaseException as e:
            seconds = clock.stop(finished=False)
            if not isinstance(e, Exception):
                raise  # Ctrl-C: the seconds so far are saved for the next invocation
            status[st.name] = {"stage": st.name, "seconds": seconds, "ok": False,
                               "error": str(e).splitlines()[0] if str(e) else type(e).__name__}
            print(f"    FAILED: {status[st.name]['error']}", flush=True)
            if not keep_going and st.name.split("@")[0] in (*DATA_STAGES, "train-any2policy"):
                raise
        finally:
            if after_each is not None:
                after_each()
    return status


def claims(by_seed: dict[int, list]) -> str:
    """Where the numbers agree with the paper's three claims, computed, not asserted.

    `by_seed`: training seed -> its evaluation records. Two models are compared on a pairing only over
    the training seeds both have (pooled): in a run part-way through a seed, one side would otherwise
    pool more seeds than the other, and seeds move a model more than most differences measured here.
    """
    from any2policy.eval.report import summarise
    from any2policy.eval.stats import wilson_interval

    cells = {s: summarise(recs) for s, recs in by_seed.items()}
    all_seeds = sorted(s for s in cells if cells[s])
    lines = ["## The paper's three claims, checked on this run", ""]

    def pooled(pol: str, pairing: str, other: tuple[str, str], scope: str):
        """(rate, CI) of pol on pairing and of other = (policy, pairing), over their common seeds."""
        common = [s for s in all_seeds if (pol, pairing, scope) in cells[s] and (*other, scope) in cells[s]]
        out = []
        for key in ((pol, pairing, scope), (*other, scope)):
            k, n = (sum(getattr(cells[s][key], f) for s in common) for f in ("successes", "n"))
            out.append((k / n, wilson_interval(k, n)) if n else None)
        return (*out, common) if common else (None, None, common)

    def seeds_note(used: set[int]) -> str:
        return "" if used == set(all_seeds) or not used else \
            f" Partial: training seeds {', '.join(map(str, sorted(used)))} of {', '.join(map(str, all_seeds))} compared."

    def compare(a: str, b: str, pairings: list[str], what: str, scope: str = "all") -> str:
        wins = losses = sep = sep_against = n = 0
        used: set[int] = set()
        for p in pairings:
            ra, rb, common = pooled(a, p, (b, p), scope)
            if ra and rb:
                n += 1
                used |= set(common)
                wins += ra[0] > rb[0]
                losses += ra[0] < rb[0]
                sep += ra[1][0] > rb[1][1]  # a's CI entirely above b's
                sep_against += rb[1][0] > ra[1][1]
        if not n:
            return f"- {what}: not measured (a model did not train or was not evaluated)."
        # equal rates everywhere (e.g. 0 % for both on a smoke run) say nothing either way
        verdict = "no verdict (equal on every pairing)" if wins == losses == 0 else \
            "agrees" if wins > n / 2 else "disagrees"
        # a count of small differences is not a result
        noise = ", within noise: no pairing separated either way" if wins != losses and not sep and not sep_against else ""
        partial = f" Partial: {n} of {len(pairings)} pairings measured so far." if n < len(pairings) else ""
        return (f"- {what}: {a} is higher on {wins}/{n} pairings ({sep} with non-overlapping 95 % CIs, "
                f"{sep_against} the other way) -> {verdict} with the paper{noise}.{partial}{seeds_note(used)}")

    single = [p.name for p in parse_pairings("table1")]
    for scope in ("all", "multi-goal"):
        lines.append(f"**Tasks: {scope}**")
        lines.append(compare("any2policy", "no-alignment", single, "Claim 2 (embodied alignment helps)", scope))
        lines.append(compare("any2policy", "modality-specific", single,
                             "Claim 1 (multi-modal training beats modality-specific)", scope))
        # each combination against text -> image of the same model, over the seeds that have both
        measured, used = {}, set()
        for p in (p.name for p in parse_pairings("table4")):
            rc, rt, common = pooled("any2policy", p, ("any2policy", "text:image"), scope)
            if rc and rt:
                measured[p], used = (rc[0], rt[0]), used | set(common)
        if measured:
            better = sum(c > t for c, t in measured.values())
            worse = sum(c < t for c, t in measured.values())
            verdict = "no verdict (all equal)" if not better and not worse else \
                "agrees" if better > len(measured) / 2 else "disagrees"
            base = pooled("any2policy", "text:image", ("any2policy", "text:image"), scope)[0]
            lines.append(f"- Claim 3 (more modalities at inference help): {better}/{len(measured)} "
                         f"combinations beat text -> image ({100 * base[0]:.0f} %) -> {verdict} with the paper."
                         f"{seeds_note(used)}")
        lines.append("")
    lines.append("A disagreement is a finding about this suite and these frozen builtin encoders (geometry, "
                 "no web-scale semantics), not a bug hidden by tuning.")
    return "\n".join(lines) + "\n"


def _status_word(v: dict) -> str:
    ok = v.get("ok", True)
    return "ok" if ok else "stopped part-way (resumes)" if ok is None else "FAILED: " + v.get("error", "")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", choices=list(SIZES), default="tiny", help="cost knob (default: %(default)s)")
    ap.add_argument("--out", default="", help="output folder (default: runs/paper_tables_<size>)")
    ap.add_argument("--workers", type=int, default=2, help="processes per stage (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0,
                    help="recording seed and first training seed (default: %(default)s)")
    ap.add_argument("--train-seeds", type=int, default=0, help="training seeds per model (default: the size's)")
    ap.add_argument("--models", default="all",
                    help="models to train and evaluate, comma-separated labels or prefixes, e.g. "
                         "'any2policy,no-alignment,modality-specific' (default: all; the controls always run)")
    ap.add_argument("--report-only", action="store_true",
                    help="run nothing: write the tables from what the stages have logged so far (a run in progress)")
    ap.add_argument("--keep-going", action="store_true", help="continue past a failing data stage")
    ap.add_argument("--record", default="",
                    help="keep the run's results (markers, episode logs, tables, dataset fingerprint) in this folder "
                         "too, and continue from what it holds (e.g. docs/records/paper_tables_small)")
    args = ap.parse_args(argv)
    from any2policy.common.log import setup_logging
    from any2policy.eval.report import CONTROLS, render_markdown, write_report

    setup_logging(0)
    size = SIZES[args.size]
    if args.train_seeds:
        size = dataclasses.replace(size, train_seeds=args.train_seeds)
    # absolute: the commands it runs store these paths in their configs, and a resumed training is
    # refused when its config's hash differs (a relative path once made it differ)
    out = Path(args.out or f"runs/paper_tables_{args.size}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    record = Path(args.record).resolve() if args.record else None
    if record is not None and (n := import_record(record, out)):
        print(f"continuing from the record {record}: {n} files copied into {out}", flush=True)
    stages, _ = build_stages(size, out, args.workers, args.seed, select_models(args.models))
    if args.report_only:
        marks = [out / "stages" / f"{st.name}.json" for st in stages]
        status = {m.stem: json.loads(m.read_text()) for m in marks if m.exists()}
    else:
        n_data = sum(st.name in DATA_STAGES for st in stages)
        status = run_stages(stages[:n_data], out, args.keep_going, number=(0, len(stages)))
        save = None
        if record is not None:  # before any model: the record's episodes must come from this dataset
            print(f"dataset fingerprint {check_fingerprint(out / 'dataset', out, record)[:12]}", flush=True)
            save = lambda: export_record(out, record)
        status |= run_stages(stages[n_data:], out, args.keep_going, after_each=save, number=(n_data, len(stages)))
    for st in stages:  # stages stopped part-way: their seconds so far
        so_far = _StageClock.saved(out / "stages", st.name)
        if st.name not in status and so_far is not None:
            status[st.name] = {"stage": st.name, "seconds": so_far, "ok": None}
    seeds = train_seeds(size, args.seed)
    by_seed = {s: read_records([eval_log(out, s)]) for s in seeds if eval_log(out, s).is_file()}
    records = [r for recs in by_seed.values() for r in recs]
    header = (f"Size `{args.size}`: suite `{size.suite}`, {size.steps} steps per model (batch {BATCH}, "
              f"preset sim), training seeds {', '.join(map(str, seeds))} (the tables pool the seeds each model has "
              f"finished, the claims compare two models on the seeds both have; recording and controls: "
              f"seed {args.seed}), {size.episodes} test episodes per task x pairing per seed.")
    notes = "\n".join([header, "",
                       "| run | status | wall time (s, every invocation added up) |", "|---|---|---|"]
                      + [f"| {k} | {_status_word(v)} | {v['seconds']:.0f} |" for k, v in status.items()])
    paths = write_report(records, out / "eval", title=f"Paper tables ({args.size})", notes=notes)
    md = render_markdown(records, title=f"Paper tables on metaworld-any ({args.size})", notes=notes)
    atomic_write_text(out / "paper_tables.md", md + "\n" + seed_table(out, seeds) + "\n" + claims(by_seed))
    if record is not None:  # the tables too (--report-only: the record's tables are brought up to date)
        export_record(out, record)
    print(claims(by_seed))
    print(f"wrote {out / 'paper_tables.md'} and {', '.join(map(str, paths.values()))} "
          f"in {time.perf_counter() - t0:.0f} s; controls: {', '.join(CONTROLS)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
