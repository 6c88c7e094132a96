"""Resolve what an evaluation needs: the policy, its dataset (instruction assets + recipe), the tasks,
the environment factory and the observation builder. One place, used by every worker process.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from any2policy.common.errors import ConfigError, MissingCheckpoint
from any2policy.common.log import get_logger
from any2policy.encoders.assets import dataset_tasks
from any2policy.eval.pairings import Pairing

log = get_logger(__name__)

# Where a policy run records the dataset it was trained on (first key found wins).
_RUN_DATASET_KEYS = ("dataset", "dataset_root", "data.dataset", "data.root")


def _run_config(path: Path) -> dict:
    import yaml

    for name in ("config.yaml", "config.json"):
        if (path / name).exists():
            return yaml.safe_load((path / name).read_text()) or {}
    return {}


def policy_kind(spec: str) -> str:
    """`expert` | `random` | `control` | `lerobot` | `any2policy` for a --policy value."""
    if spec in ("expert", "random"):
        return spec
    path = Path(spec)
    if not path.exists():
        raise MissingCheckpoint(f"--policy {spec}: no such folder (and not `expert` / `random`)")
    if (path / "control.json").exists():
        return "control"
    from any2policy.eval.lerobot_policy import is_lerobot_checkpoint

    if is_lerobot_checkpoint(path):
        return "lerobot"
    return "any2policy"


def resolve_label(spec: str) -> str:
    kind = policy_kind(spec)
    if kind == "control":
        return json.loads((Path(spec) / "control.json").read_text())["kind"]
    if kind == "lerobot":
        from any2policy.eval.lerobot_policy import find_pretrained

        return "lerobot-" + json.loads((find_pretrained(spec) / "config.json").read_text())["type"]
    return run_folder(spec).name if kind == "any2policy" else kind


def resolve_train_seed(spec: str) -> int:
    """The training seed of the model behind --policy: an Any2Policy run's `config.yaml` `train.seed`, a
    control's `control.json` config seed, a LeRobot checkpoint's `train_config.json` seed; else 0 (the
    expert, a random policy, a run that records none)."""
    kind = policy_kind(spec)
    seed: Any = None
    if kind == "any2policy":
        seed = (_run_config(run_folder(spec)).get("train") or {}).get("seed")
    elif kind == "control":
        meta = json.loads((Path(spec) / "control.json").read_text())
        seed = meta.get("seed", (meta.get("config") or {}).get("seed"))
    elif kind == "lerobot":
        from any2policy.eval.lerobot_policy import find_pretrained

        train_config = find_pretrained(spec) / "train_config.json"
        seed = json.loads(train_config.read_text()).get("seed") if train_config.is_file() else None
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise ConfigError(f"--policy {spec}: its training seed {seed!r} is not an integer; give --train-seed")
    return int(seed or 0)


def run_folder(spec: str | Path) -> Path:
    """A training run's folder from `--policy RUN` or `--policy RUN/pretrained_model` (resolved)."""
    path = Path(spec).resolve()
    return path.parent if path.name == "pretrained_model" else path


def exported_config(spec: str | Path) -> Path | None:
    """An Any2Policy run's exported `config.json` (in RUN/pretrained_model/, or RUN itself when given the
    export folder), None when it has none."""
    run = run_folder(spec)
    return next((p / "config.json" for p in (run / "pretrained_model", run) if (p / "config.json").is_file()), None)


def resolve_dataset(cfg) -> Path | None:
    """The dataset root: --dataset, else the one the policy was trained on, else None."""
    if cfg.dataset:
        root = Path(cfg.dataset)
    else:
        root = None
        kind = policy_kind(cfg.policy)
        if kind == "control":
            root = Path(json.loads((Path(cfg.policy) / "control.json").read_text())["dataset"])
        elif kind == "any2policy":
            conf = _run_config(Path(cfg.policy))
            for key in _RUN_DATASET_KEYS:
                node: Any = conf
                for part in key.split("."):
                    node = node.get(part) if isinstance(node, dict) else None
                if isinstance(node, str):
                    root = Path(node)
                    break
        if root is None:
            return None
    if not (root / "meta" / "info.json").exists():
        raise ConfigError(f"--dataset {root}: not a converted dataset (no meta/info.json)")
    return root


def resolve_tasks(cfg) -> list[str]:
    """The task names of --tasks (a family name, e.g. `reach-colors`, stands for its goals), else the dataset's."""
    from any2policy.envs.tasks import FAMILIES, family_tasks, get_task

    if cfg.tasks:
        names = list(dict.fromkeys(t for n in cfg.tasks for t in (family_tasks(n) if n in FAMILIES else [n])))
    else:
        root = resolve_dataset(cfg)
        if root is None:
            raise ConfigError(f"--policy {cfg.policy}: name the tasks (--tasks a,b) or the dataset (--dataset DIR)")
        names = sorted(dataset_tasks(root))
    for n in names:
        get_task(n)  # one clear error for an unknown name
    return names


class InstructionProvider:
    """The held-out instruction of a task for one episode: a paraphrase, a voice, a goal image, a demo.

    With a dataset, assets come from its test split (`InstructionAssets(root).for_task(i, split="test")`);
    which one of several is used is drawn from the episode seed, so every pairing of the same seed gets
    the same paraphrase / voice / goal image / demo, alone or in a combination. Without a dataset (the scripted expert, a random policy) only text and
    speech exist: the task's held-out paraphrase from tasks.yaml, spoken by espeak-ng.
    """

    KEYS: ClassVar[dict[str, str]] = {"text": "texts", "audio": "audio", "image_goal": "goal_images", "video_demo": "demo_videos"}

    def __init__(self, dataset: Path | None, assets: dict[str, dict[str, list]] | None = None):
        self.dataset = dataset  # dataset root with meta/any2policy/instructions.json, or None
        self._assets = None
        self._given = assets or {}  # task -> {texts, audio, goal_images, demo_videos}: assets made by the caller
        self._index: dict[str, int] = {}
        self._cache: dict[int, dict] = {}
        if dataset is not None:
            from any2policy.data.instructions import InstructionAssets

            self._assets = InstructionAssets(dataset)
            self._index = dataset_tasks(dataset)

    def _for_task(self, task: str) -> dict[str, list]:
        if task in self._given:
            return self._given[task]
        if self._assets is not None:
            if task not in self._index:
                raise ConfigError(f"task {task!r} is not in dataset {self.dataset} "
                                  f"(it has {', '.join(sorted(self._index))})")
            i = self._index[task]
            if i not in self._cache:
                test, train = self._assets.for_task(i, split="test"), None
                merged = {}
                for m, key in self.KEYS.items():
                    if len(test.get(key) or []):
                        merged[key] = test[key]
                    else:  # a tiny dataset has no held-out episode for this asset: say so in every record
                        train = train or self._assets.for_task(i, split="train")
                        merged[key] = train.get(key) or []
                        merged[f"{key}_split"] = "train"
                        if merged[key]:
                            log.warning("task %s: no held-out %s in %s; using a training one", task, m, self.dataset)
                self._cache[i] = merged
            return self._cache[i]
        from any2policy.data.tts import speak
        from any2policy.envs.tasks import load_task_texts

        texts, voices = load_task_texts()
        if task not in texts:
            raise ConfigError(f"task {task!r} has no paraphrases in tasks.yaml")
        held = texts[task].for_split("test")
        # kept: espeak runs once per task, not once per draw (the expert draws its text beside a non-text pairing)
        self._given[task] = {"texts": held, "audio": [speak(held[0], voices[-1])]}
        return self._given[task]

    def __call__(self, task: str, pairing: Pairing, seed: int) -> tuple[dict[str, Any], dict[str, Any]]:
        """({modality: raw asset}, {modality: which asset index}) for this episode."""
        from any2policy.envs.positions import stable_hash

        assets = self._for_task(task)
        episode_seed = [stable_hash(task), int(seed)]
        out, used = {}, {}
        for m in pairing.instructions:
            pool = assets.get(self.KEYS[m]) or []
            if len(pool) == 0:
                raise ConfigError(f"task {task!r} has no held-out {m} instruction "
                                  f"({'dataset ' + str(self.dataset) if self.dataset else 'no dataset given'})")
            # A fresh stream per modality, seeded by (task, seed) alone: a combination gets the very
            # asset each of its modalities gets alone (one stream shared along the pairing gave the second
            # modality the stream's second draw, so text+audio spoke another voice than audio did).
            k = int(np.random.default_rng(episode_seed).integers(len(pool)))
            out[m] = pool[k]
            used[m] = k
            if assets.get(f"{self.KEYS[m]}_split") == "train":
                used[f"{m}_split"] = "train"  # not held out (the dataset had none): flagged per episode
        if "text" in out:
            used["text_value"] = out["text"]
        return out, used


def load_policy(cfg) -> Any:
    kind = policy_kind(cfg.policy)
    if kind == "expert":
        from any2policy.eval.policies import ExpertPolicy

        return ExpertPolicy(cfg.label or "expert")
    if kind == "random":
        from any2policy.eval.policies import RandomPolicy

        return RandomPolicy(name=cfg.label or "random")
    if kind == "control":
        from any2policy.eval.controls import ControlPolicy

        return ControlPolicy(cfg.policy, name=cfg.label or None)
    if kind == "lerobot":
        from any2policy.eval.lerobot_policy import LeRobotPolicy

        return LeRobotPolicy(cfg.policy, name=cfg.label or None, device=cfg.device)
    from any2policy.eval.agent_policy import Any2PolicyPolicy

    return Any2PolicyPolicy(cfg.policy, name=cfg.label or None, device=cfg.device,
                            temporal_ensemble=cfg.temporal_ensemble, goal_filter=cfg.goal_filter)


def dataset_recipe(dataset: Path | None):
    """The recipe a dataset was converted with (kept beside it), else the suite's own recipe."""
    from any2policy.data.recipe import Recipe

    for cand in ([dataset / "meta" / "any2policy" / "recipe.yaml"] if dataset is not None else []) + \
            [Path(__file__).resolve().parents[2] / "datasets" / "metaworld-any" / "recipe.yaml"]:
        if cand.exists():
            return Recipe.load(cand)
    return None


def dataset_resolution(dataset: Path | None) -> dict[str, int]:
    """`{width, height}` of the dataset's colour cameras (so the rollouts render what the policy was
    trained on: a suite recorded with --resolution 224 was evaluated at 128), {} without a dataset."""
    info = dataset / "meta" / "info.json" if dataset is not None else None
    if info is None or not info.is_file():
        return {}
    feats = json.loads(info.read_text()).get("features", {})
    sizes = {tuple(f["shape"][:2]) for k, f in feats.items()
             if k.startswith("observation.images.") and len(f.get("shape", [])) == 3 and f["shape"][-1] == 3}
    if len(sizes) > 1:
        raise ConfigError(f"{info}: the cameras have different sizes {sorted(sizes)}; the simulated rig renders one")
    if not sizes:
        return {}
    (height, width), = sizes
    return {"height": int(height), "width": int(width)}


def build_context(cfg) -> dict[str, Any]:
    """Everything a worker needs to run episodes of `cfg` (policy, envs, instructions, observations)."""
    from any2policy.envs.suite import SimConfig, make_env
    from any2policy.envs.tasks import get_task
    from any2policy.eval.rollout import ObservationBuilder

    dataset = resolve_dataset(cfg)
    sim = SimConfig(mesh_faces=cfg.mesh_faces, scene_view=cfg.scene_view, operator=cfg.operator,
                    **dataset_resolution(dataset),
                    **({"max_steps": cfg.max_steps} if cfg.max_steps else {}))
    max_steps = sim.max_steps

    def family_of(task: str) -> str:
        fam = get_task(task).family
        return "" if fam == "mt10" else fam

    return {
        "cfg": cfg,
        "label": cfg.label,
        "policy": load_policy(cfg),
        "instructions": InstructionProvider(dataset),
        "builder": ObservationBuilder(dataset_recipe(dataset), camera=sim.cameras[0]),
        "sim": sim,
        "make_env": lambda task, seed: make_env(task, seed, sim, split="test"),
        "max_steps": max_steps,
        "fps": round(sim.control_hz),
        "family_of": family_of,
    }
