"""Evaluate one policy over tasks x pairings x test seeds, in worker processes, into a JSONL log.

    any2policy eval --policy RUN --suite metaworld-any --pairs all --episodes 10 --workers 2 --out DIR

Episode `i` of every task uses seed `seed + i` for every pairing, so pairings are compared on the same
unseen initial states (a paired design: differences between pairings are not placement luck). The
environment draws its object/goal placement from the task's *test* split (`any2policy.envs`), disjoint
from the positions recorded for training. Finished episodes are appended to `episodes.jsonl` one by
one; a rerun of the same command skips them, so a killed evaluation resumes where it stopped.

With `swap`, every episode of a multi-goal family task is run a second time with the instruction of a
sibling goal of the same family (`swap_sibling`), on the same scene, success still measured on the asked
goal: a policy that follows its instruction fails it (the swap gap, `report.swap_gaps`).
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing as mp
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from any2policy.common.errors import ConfigError
from any2policy.common.io import atomic_write_json
from any2policy.common.log import get_logger, progress
from any2policy.eval.pairings import INSTRUCTIONS, PAIRING_GROUPS, Pairing, parse_pairings
from any2policy.eval.records import EpisodeRecord, append_record, done_keys, read_records

log = get_logger(__name__)


@dataclass
class EvalConfig:
    """Everything that decides which episodes run and how; saved as `DIR/eval_config.json`."""

    policy: str  # "expert" | "random" | a training run folder | a LeRobot `pretrained_model` folder
    out: str  # output folder (episodes.jsonl, results.*, plots, videos)
    suite: str = "metaworld-any"  # simulated suite name (any2policy.envs)
    tasks: list[str] = field(default_factory=list)  # task names; [] = the dataset's tasks (or the suite size's)
    size: str = "small"  # suite size used when neither --tasks nor a dataset names the tasks
    pairings: list[str] = field(default_factory=lambda: ["text:image"])  # Pairing names
    episodes: int = 10  # test episodes per task x pairing (paper: 10 trials)
    seed: int = 0  # episode i uses seed + i (test-split placement)
    workers: int = 1  # worker processes (each owns its envs and its copy of the policy)
    max_steps: int = 0  # control steps before an episode counts as failed (0 = the suite's horizon)
    videos_per_pairing: int = 2  # rollout mp4s kept per pairing (the first episodes of the first task)
    dataset: str = ""  # dataset root for instruction assets + recipe ("" = the one the run trained on)
    label: str = ""  # policy label in the log/report ("" = derived from the policy)
    device: str = "cpu"  # torch device for learned policies
    temporal_ensemble: float | None = None  # Any2Policy runs: ACT temporal-ensembling coeff (None = the run's config)
    goal_filter: str | None = None  # Any2Policy runs: what the goal token reads over an episode (None = the run's)
    # triangles per mesh the renderer draws (SimConfig.mesh_faces); match the recording: 0 for datasets
    # recorded before simplified meshes existed
    mesh_faces: int = 800
    scene_view: str = "workspace"  # where the scene camera stands (SimConfig.scene_view); match the recording
    # the scripted operator behind `--policy expert` and env.expert_action (SimConfig.operator); a
    # learned policy's observations do not depend on it
    operator: str = "metaworld"
    # the swap control: also run every family episode with a sibling goal's instruction (`swap_sibling`)
    swap: bool = False
    # Any2Policy runs with a goal head: every episode's goal token and controller read the goal the scripted
    # expert's own episode of the same scene gives in hindsight (`rollout.expert_hindsight`), not the head's
    # estimate: how well the policy acts once it knows the goal. Its episodes log as LABEL+given-goal.
    goal_given: bool = False
    # training seed of the evaluated model, logged per episode (the bootstrap's upper level); None = the
    # run's own (`loading.resolve_train_seed`: config.yaml train.seed, control.json's seed, else 0)
    train_seed: int | None = None


# Settings that change what an episode of a given (label, task, pairing, seed) does: a rerun into the same
# folder with another value would keep the earlier episodes as done and mix the two. The policy itself
# is not among them: one label may cover several runs on different pairings (paper_tables'
# modality-specific models).
OUTCOME_SETTINGS = ("max_steps", "mesh_faces", "scene_view", "operator", "temporal_ensemble", "goal_filter",
                    "goal_given", "dataset")


def check_same_settings(saved: Path, cfg: EvalConfig, derived_label: bool = False) -> None:
    """Refuse to add episodes under `cfg.label` to a log whose earlier ones ran with other settings;
    with a label derived from the policy (no --label), also from another policy (two runs named alike,
    two `blind` controls, two ACT checkpoints)."""
    from any2policy.eval.loading import run_folder

    if not saved.is_file():
        return
    before = json.loads(saved.read_text())

    def norm(key: str, value: Any) -> Any:
        if key not in ("dataset", "policy") or not value or value in ("expert", "random"):
            return value
        return str(run_folder(value) if key == "policy" else Path(value).resolve())

    keys = (*OUTCOME_SETTINGS, "policy") if derived_label else OUTCOME_SETTINGS
    changed = [f"{k} {before.get(k)!r} -> {getattr(cfg, k)!r}" for k in keys
               if k in before and norm(k, before[k]) != norm(k, getattr(cfg, k))]
    if changed:
        raise ConfigError(f"{saved}: the episodes logged as {cfg.label!r} in this folder ran with other settings "
                          f"({'; '.join(changed)}); they would be mixed with these: use another --out or --label")


def check_goal_given(policy: str) -> None:
    """`goal_given` needs an Any2Policy run with a goal head trained on hindsight labels."""
    from any2policy.encoders.dataset import HINDSIGHT, SampleConfig
    from any2policy.eval.loading import exported_config, policy_kind

    if policy_kind(policy) != "any2policy":
        raise ConfigError(f"--goal-given: {policy} is not an Any2Policy run (only its goal token can be given a goal)")
    config = exported_config(policy)
    meta = json.loads(config.read_text()) if config is not None else {}
    sample = meta.get("sample") or {}
    keys = SampleConfig(goal_key=sample.get("goal_key"), goal_context=sample.get("goal_context", ())).goal_keys
    if not (meta.get("policy") or {}).get("goal_dim") or not keys or any(k not in HINDSIGHT for k in keys):
        raise ConfigError(f"--goal-given: {policy} has no goal head trained on hindsight labels "
                          f"({', '.join(HINDSIGHT)}; its goal labels: {list(keys) or 'none'})")


def untakeable_pairings(policy: str, pairings: list[str]) -> tuple[list[str], str]:
    """(the pairings of `pairings` the policy was not trained to take, what it was trained on).

    An Any2Policy run silently leaves out the modalities it lacks (a text -> image model's "audio -> point
    cloud" cell would be "no instruction, image" under another name), and LeRobot's policies read the task
    text and the cameras only. An Any2Policy run trained with no instruction at all (the instruction-blind
    control) takes any instruction side: it ignores it by construction, which is what it is there to
    measure. The expert, random and the controls take any pairing (they ignore what they do not read)."""
    from any2policy.eval.loading import exported_config, policy_kind

    kind = policy_kind(policy)
    if kind == "lerobot":
        trained, what = ({"text"}, {"image"}), "LeRobot policies take the task text and the cameras"
    elif kind == "any2policy":
        config = exported_config(policy)
        if config is None:
            return [], ""  # the loader names the missing checkpoint
        pol = json.loads(config.read_text()).get("policy", {})
        blind = not pol.get("instructions")
        trained = (set(INSTRUCTIONS) if blind else set(pol["instructions"]), set(pol.get("observations") or ()))
        what = f"trained on {', '.join(sorted(trained[0])) if not blind else 'no instruction'} -> " \
               f"{', '.join(sorted(trained[1]))}"
    else:
        return [], ""
    bad = [name for name in pairings
           if not (set((p := Pairing.parse(name)).instructions) <= trained[0] and set(p.observations) <= trained[1])]
    return bad, what


def check_pairings(cfg: EvalConfig) -> None:
    """Refuse pairings the policy was not trained to take (:func:`untakeable_pairings`), naming them."""
    bad, what = untakeable_pairings(cfg.policy, cfg.pairings)
    if bad:
        raise ConfigError(f"--policy {cfg.policy}: cannot take pairing(s) {', '.join(bad)} ({what}); "
                          "choose --pairs among the modalities it has")


def pairings_for(policy: str, spec: str) -> list[str]:
    """`--pairs SPEC` for `policy`: a group (`all`, `table1`, `table4`) means the group's pairings the policy
    takes, and the ones it skips are named in a warning; a pairing named outright stays, so that
    :func:`check_pairings` refuses it if the policy cannot take it."""
    named = [p.name for p in parse_pairings(spec)]
    groups = [part.strip() for part in spec.split(",") if part.strip() in PAIRING_GROUPS]
    if not groups:
        return named
    explicit = {p.name for part in spec.split(",") if part.strip() and part.strip() not in PAIRING_GROUPS
                for p in parse_pairings(part)}
    bad, what = untakeable_pairings(policy, [n for n in named if n not in explicit])
    if bad:
        log.warning("--pairs %s: skipping %d pairing(s) %s cannot take (%s): %s", ",".join(groups), len(bad), policy,
                    what, ", ".join(bad))
    keep = [n for n in named if n not in bad]
    if not keep:
        raise ConfigError(f"--pairs {spec}: --policy {policy} takes none of these pairings ({what})")
    return keep


@dataclass(frozen=True)
class Job:
    task: str  # suite task (the asked goal: success is measured on it)
    pairing: str  # Pairing.name
    seed: int  # env seed
    video: str  # relative mp4 path to write, "" = none
    instruction_task: str = ""  # swap control: the sibling task whose instruction is given; "" = the task's own

    @property
    def condition(self) -> str:
        return "swap" if self.instruction_task else "own"


def swap_sibling(task: str, seed: int) -> str | None:
    """The sibling goal whose instruction the swap episode of (task, seed) is given; None for a stock task.

    Within one scene (seed) the siblings are the family's goals cyclically shifted by 1 + seed % (G - 1):
    every goal gets another goal's instruction and every instruction is given once per scene; over
    consecutive seeds each goal is given each of its siblings' instructions equally often.
    """
    from any2policy.envs.tasks import family_tasks, get_task

    spec = get_task(task)
    goals = family_tasks(spec.family) if spec.family_spec is not None else []
    if len(goals) < 2:
        return None
    return goals[(spec.goal_index + 1 + seed % (len(goals) - 1)) % len(goals)]


# ------------------------------------------------------------------------------------------------
# worker side: one policy, one instruction source, one observation builder per process

_WORKER: dict[str, Any] = {}


def _init_worker(cfg_dict: dict) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from any2policy.common.mujoco_setup import setup_mujoco

    setup_mujoco()
    import torch

    torch.set_num_threads(1)  # the workers are the parallelism; one BLAS thread each
    from any2policy.eval.loading import build_context

    _WORKER.clear()
    _WORKER.update(build_context(EvalConfig(**cfg_dict)))


def _env_for(ctx: dict, task: str, seed: int):
    """The worker's environment of `task`, re-seeded for this episode.

    Building a Meta-World scene costs ~1 s, more than a short episode, so each worker keeps one
    environment per task and moves it to the next seed; `reset()` then draws that seed's test layout,
    exactly as a freshly made environment would (tested: first frames are identical).
    """
    envs = ctx.setdefault("envs", {})
    if task not in envs:
        envs[task] = ctx["make_env"](task, seed)
    env = envs[task]
    env.seed = int(seed)
    return env


def _run_job(job: Job, ctx: dict | None = None) -> EpisodeRecord:
    """One episode in this worker's context (or in `ctx`, e.g. a context a test assembled)."""
    from any2policy.envs.tasks import get_task
    from any2policy.eval.rollout import run_episode, write_video

    ctx = _WORKER if ctx is None else ctx
    cfg: EvalConfig = ctx["cfg"]
    pairing = Pairing.parse(job.pairing)
    env = _env_for(ctx, job.task, job.seed)
    source = job.instruction_task or job.task
    # a swap episode draws the sibling's assets exactly as the sibling's own episode of this seed does
    instruction, used = ctx["instructions"](source, pairing, job.seed)
    policy = ctx["policy"]
    if getattr(policy, "reads_text", False) and "text" not in instruction:
        # the scripted expert finds its goal in the text only: give it the text of the same task and seed
        text, _ = ctx["instructions"](source, Pairing(("text",), pairing.observations), job.seed)
        instruction = {**instruction, "text": text["text"]}
    named = get_task(source).goal_index if job.instruction_task else None
    if cfg.goal_given:  # the asked goal's, also in a swap episode: what the policy does with a known goal
        from any2policy.eval.rollout import give_expert_goal

        give_expert_goal(policy, env, ctx["max_steps"])
    out = run_episode(env, policy, instruction, pairing, ctx["builder"], job.seed, ctx["max_steps"],
                      record_video=bool(job.video), named_goal=named)
    if job.video and out.frames:
        write_video(Path(cfg.out) / job.video, out.frames, fps=ctx["fps"])
    return EpisodeRecord(policy=ctx["label"], task=job.task, family=ctx["family_of"](job.task),
                         pairing=job.pairing, seed=job.seed, success=out.success, steps=out.steps, ret=out.ret,
                         wall_s=round(out.wall_s, 3), video=job.video if out.frames else "",
                         extra={**used, **({"first_target": out.first_target} if out.first_target else {})},
                         condition=job.condition, instruction_task=source, train_seed=int(cfg.train_seed or 0))


# ------------------------------------------------------------------------------------------------
# driver side

def plan_jobs(cfg: EvalConfig, tasks: list[str], label: str) -> list[Job]:
    """Every (task, pairing, seed), and with `cfg.swap` its swap episode on a family task; the first
    episodes of the first task of each pairing keep a video (own instruction only)."""
    jobs = []
    for p in cfg.pairings:
        for ti, task in enumerate(tasks):
            for i in range(cfg.episodes):
                seed = cfg.seed + i
                video = ""
                if ti == 0 and i < cfg.videos_per_pairing:
                    video = f"videos/{label}/{p.replace(':', '__')}/{task}_seed{seed}.mp4"
                jobs.append(Job(task, p, seed, video))
                sibling = swap_sibling(task, seed) if cfg.swap else None
                if sibling:
                    jobs.append(Job(task, p, seed, "", instruction_task=sibling))
    return jobs


def evaluate(cfg: EvalConfig) -> list[EpisodeRecord]:
    """Run every missing episode of `cfg` and return all records of this policy label in `cfg.out`."""
    from any2policy.eval.loading import resolve_label, resolve_tasks, resolve_train_seed

    for p in cfg.pairings:
        Pairing.parse(p)  # fail on a bad name before any worker starts
    check_pairings(cfg)
    if cfg.episodes < 1 or cfg.workers < 1:
        raise ConfigError(f"--episodes and --workers must be >= 1 (got {cfg.episodes}, {cfg.workers})")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    derived = not cfg.label
    label = cfg.label or resolve_label(cfg.policy)
    if derived and label == "expert" and cfg.operator != "metaworld":
        label = f"expert-{cfg.operator}"  # another operator is another policy: never "done" by the first's episodes
    if cfg.goal_given:
        check_goal_given(cfg.policy)
        if derived:
            label = f"{label}+given-goal"  # another condition of the same model: its own rows in the report
    cfg.label = label
    tasks = resolve_tasks(cfg)
    cfg.tasks = tasks
    if cfg.train_seed is None:
        cfg.train_seed = resolve_train_seed(cfg.policy)
    log_path = out / "episodes.jsonl"
    done = done_keys(log_path)
    if any(key[0] == label for key in done):
        check_same_settings(out / f"eval_config_{label}.json", cfg, derived_label=derived)
    atomic_write_json(out / f"eval_config_{label}.json", asdict(cfg))
    jobs = plan_jobs(cfg, tasks, label)
    todo = [j for j in jobs if (label, j.task, j.pairing, j.seed, j.condition, cfg.train_seed) not in done]
    total = len(jobs)
    if len(todo) < total:
        log.info("%s: %d of %d episodes already in %s, running the other %d", label, total - len(todo), total,
                 log_path, len(todo))
    log.info("evaluating %s (training seed %d) on %d tasks x %d pairings x %d episodes%s with %d worker(s)", label,
             cfg.train_seed, len(tasks), len(cfg.pairings), cfg.episodes,
             " (+ the swap control on the family tasks)" if cfg.swap else "", cfg.workers)
    bar = progress(total=len(todo), desc=f"eval {label}", unit="ep")
    wins = 0

    def record(rec: EpisodeRecord) -> None:
        nonlocal wins
        append_record(log_path, rec)
        wins += rec.success
        bar.update(1)
        bar.set_postfix(success=f"{wins}/{bar.n}")

    cfg_dict = asdict(cfg)
    if cfg.workers == 1:
        _init_worker(cfg_dict)
        for job in todo:
            record(_run_job(job))
    else:
        # spawn, not fork: every worker gets a fresh GL context and its own torch/mujoco state.
        with cf.ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                    initargs=(cfg_dict,)) as pool:
            for fut in cf.as_completed([pool.submit(_run_job, j) for j in todo]):
                record(fut.result())
    bar.close()
    return [r for r in read_records([log_path]) if r.policy == label and r.train_seed == cfg.train_seed]
