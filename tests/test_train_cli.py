"""`any2policy train` end to end on a tiny real LeRobot v3 dataset (encoders' test builder) and its cache:
overfitting, resume after a real SIGKILL, torchrun data-parallel parity, export + control API."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from any2policy.cli import build_command_parser
from any2policy.common.errors import ConfigError

pytestmark = pytest.mark.xdist_group("train_cli")
torch.set_num_threads(1)  # as the subprocesses (--threads 1): identical kernels, and no oversubscription
ROOT = Path(__file__).resolve().parents[1]
# the paper's single action and history token, which these tests were written for (the defaults chunk)
TINY = "policy: {d_model: 32, n_head: 2, n_layer: 1, tokenlearner_hidden: 16, dropout: 0.0, video_frames: 2,\n" \
       "         modality_sampling: none, chunk_size: 1, history_action: true}\n"
STEPS = 300


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    sys.path.insert(0, str(ROOT / "tests"))
    from _synth_encoders import make_dataset

    return make_dataset(tmp_path_factory.mktemp("ds") / "tiny")  # the reference run builds its feature cache


def train_args(dataset: Path, out: Path, cfg: Path, *extra: str) -> list[str]:
    return ["--dataset", str(dataset), "--out", str(out), "--config", str(cfg), "--steps", str(STEPS),
            "--batch-size", "4", "--preset", "sim", "--log-every", "1", "--ckpt-every", "25", "--threads", "1",
            "--observations", "image,video,pointcloud,state", *extra]


def run_in_process(argv: list[str]) -> int:
    from any2policy.train.bc import train_bc
    from any2policy.train.commands import build_config

    parser, _ = build_command_parser("train")
    args = parser.parse_args(argv)
    return train_bc(build_config(args), args.out, resume=args.resume).step


def losses(run: Path) -> list[tuple[int, float]]:
    with open(run / "metrics.csv") as f:
        return [(int(r["step"]), float(r["loss"])) for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ref")
    (tmp / "tiny.yaml").write_text(TINY)
    out = tmp / "run"
    assert run_in_process(train_args(dataset, out, tmp / "tiny.yaml")) == STEPS
    return out


def test_a_policy_without_the_robot_state_trains(dataset, tmp_path):
    """--observations image: the dataset's state statistics are not forced into a policy that has no
    state input (its state buffers keep the configured size, 7 here, not the dataset's)."""
    from any2policy.policy import Any2Policy

    (tmp_path / "tiny.yaml").write_text(TINY.replace("history_action: true}", "history_action: true, state_dim: 7}"))
    out = tmp_path / "run"
    assert run_in_process(train_args(dataset, out, tmp_path / "tiny.yaml", "--observations", "image",
                                     "--steps", "3")) == 3
    model, _ = Any2Policy.from_pretrained(out / "pretrained_model")
    assert model.cfg.observations == ("image",) and model.state_in is None


def test_a_dataset_smaller_than_the_batch_trains_as_one_batch(dataset, tmp_path, caplog):
    """--batch-size above the dataset's sample count: a warning, and every step is the whole dataset (the
    run's config.yaml says so), where the trainer used to refuse."""
    import yaml

    (tmp_path / "tiny.yaml").write_text(TINY)
    out = tmp_path / "run"
    with caplog.at_level("WARNING"):
        assert run_in_process(train_args(dataset, out, tmp_path / "tiny.yaml", "--steps", "2",
                                         "--batch-size", "100000")) == 2
    batch = yaml.safe_load((out / "config.yaml").read_text())["train"]["batch_size"]
    assert 0 < batch < 100000 and f"training on all of them as one batch of {batch}" in caplog.text
    assert f"has {batch} training samples, fewer than train.batch_size 100000" in caplog.text


def test_grid_token_option_trains_and_reaches_the_model_card(dataset, tmp_path):
    from any2policy.policy import Any2Policy

    (tmp_path / "tiny.yaml").write_text(
        TINY.replace("history_action: true}", "history_action: true, image_grid_token: 2}"))
    out = tmp_path / "run"
    assert run_in_process(train_args(dataset, out, tmp_path / "tiny.yaml", "--steps", "3")) == 3
    model, _ = Any2Policy.from_pretrained(out / "pretrained_model")
    assert model.tokenizers["image"].grid is not None
    card = (out / "README.md").read_text()
    assert "1 grid token per image (2 channels per position)" in card


def test_tiny_dataset_is_overfitted(reference):
    ls = [v for _, v in losses(reference)]
    first, last = np.mean(ls[:5]), np.mean(ls[-20:])
    assert last < first / 10, (first, last)
    for name in ("README.md", "curves.png", "config.yaml", "pretrained_model/config.json",
                 "pretrained_model/model.safetensors"):
        assert (reference / name).is_file(), name
    card = (reference / "README.md").read_text()
    assert "Steps: 300" in card and "image, video, pointcloud, state" in card and "text, audio" in card


def test_resume_after_sigkill_continues_exactly(dataset, reference, tmp_path):
    (tmp_path / "tiny.yaml").write_text(TINY)
    out = tmp_path / "run"
    argv = train_args(dataset, out, tmp_path / "tiny.yaml")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "any2policy.cli", "train", *argv], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ckpt = out / "checkpoints" / "step_00000050.safetensors"
    deadline = time.monotonic() + 240
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:]  # killed mid-run, not finished
    killed_at = max(s for s, _ in losses(out))
    assert 50 <= killed_at < STEPS
    assert run_in_process(argv + ["--resume"]) == STEPS
    assert losses(out) == losses(reference)  # same loss at every step, before and after the kill


def test_resume_with_another_config_is_refused(dataset, reference, tmp_path):
    (tmp_path / "other.yaml").write_text(TINY.replace("n_layer: 1", "n_layer: 2"))
    with pytest.raises(ConfigError, match="different config"):
        run_in_process(train_args(dataset, reference, tmp_path / "other.yaml", "--resume"))


def test_torchrun_two_processes_match_one(dataset, tmp_path):
    (tmp_path / "tiny.yaml").write_text(TINY)
    common = ["--steps", "6", "--ckpt-every", "100"]
    single = tmp_path / "single"
    run_in_process(train_args(dataset, single, tmp_path / "tiny.yaml") + common)
    ddp = tmp_path / "ddp"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                        str(29500 + os.getpid() % 1000), "-m", "any2policy.cli", "train",
                        *train_args(dataset, ddp, tmp_path / "tiny.yaml"), *common],
                       env=env, capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    a, b = losses(single), losses(ddp)
    assert [s for s, _ in a] == [s for s, _ in b] == list(range(1, 7))
    np.testing.assert_allclose([v for _, v in b], [v for _, v in a], rtol=1e-4, atol=1e-6)


def test_exported_policy_acts_through_the_control_api(reference):
    from any2policy.policy.control import load_agent

    agent = load_agent(reference)
    rng = np.random.default_rng(0)
    calls = []
    original = agent.policy.encode_instruction
    agent.policy.encode_instruction = lambda b: calls.append(1) or original(b)
    agent.reset({"text": "open the drawer", "audio": (rng.normal(size=16000) * 3000).astype(np.int16)})
    obs = {"image": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
           "pointcloud": rng.uniform(-0.5, 0.5, (64, 6)).astype(np.float32),
           "pointcloud_mask": np.ones(64, bool), "state": np.zeros(4, np.float32)}
    a1, a2 = agent.act(obs), agent.act(obs)
    assert a1.shape == (3,) and a1.dtype == np.float32 and np.isfinite(a1).all()
    assert not np.allclose(a1, a2)  # the second step sees a previous action and a 2-frame video window
    assert len(calls) == 1  # the instruction was encoded once for the episode
    assert agent.encoder._frames and len(agent.encoder._frames) == 2
    seen = []
    predict = agent.policy.predict_action
    agent.policy.predict_action = lambda b, instruction=None, **kw: seen.append(set(b)) or predict(b, instruction, **kw)
    agent.use_observations(("video", "state"))  # one pairing's view: the image only feeds the video window
    assert np.isfinite(agent.act(obs)).all()
    assert {"obs.video", "obs.video_mask", "obs.state"} <= seen[-1]
    assert not {"obs.image", "obs.pointcloud"} & seen[-1]
    assert len(agent.encoder._frames) == 2  # the window kept growing (maxlen 2) from the hidden image


def test_agent_executes_the_temporal_ensemble_of_its_chunks(reference):
    import torch

    from any2policy.policy.control import TemporalEnsemble, load_agent

    assert load_agent(reference, temporal_ensemble=0.0).ensemble is None  # single actions: nothing to ensemble
    agent = load_agent(reference)
    assert agent.ensemble is None  # the run's config asks for none
    chunks = iter([torch.tensor([[[0.0, 0.0, 0.0], [4.0, 4.0, 4.0]]]), torch.tensor([[[2.0, 2.0, 2.0], [9.0, 9.0, 9.0]]])])
    agent.policy.predict_action = lambda b, instruction=None, **kw: next(chunks)  # a chunked policy, H = 2
    agent.ensemble = TemporalEnsemble(0.0)
    agent.reset({"text": "open the drawer"})
    obs = {"image": np.zeros((32, 32, 3), np.uint8), "state": np.zeros(4, np.float32)}
    np.testing.assert_allclose(agent.act(obs), 0.0)
    np.testing.assert_allclose(agent.act(obs), 3.0)  # mean of the first chunk's 4 and the second's 2
    np.testing.assert_allclose(agent._prev_action.numpy(), 3.0)  # the history token sees what was executed


def test_the_dataset_path_is_stored_absolute_so_a_run_resumes_from_any_directory(dataset, tmp_path, monkeypatch):
    """The dataset path is part of the config hash: given relative from one directory and absolute from
    another, it must hash the same, or the resume is refused (it was, for a benchmark started with
    `--out runs/x` and continued with the absolute path)."""
    from any2policy.train.commands import build_config
    from any2policy.train.config import config_hash

    (tmp_path / "tiny.yaml").write_text(TINY)
    parser, _ = build_command_parser("train")

    def cfg_from(cwd: Path, ds: str):
        monkeypatch.chdir(cwd)
        return build_config(parser.parse_args(train_args(Path(ds), tmp_path / "run", tmp_path / "tiny.yaml")))

    relative = cfg_from(dataset.parent, dataset.name)
    absolute = cfg_from(tmp_path, str(dataset))
    assert relative.dataset == absolute.dataset == str(dataset.resolve())
    assert config_hash(relative) == config_hash(absolute)


def test_a_resume_keeps_a_saved_relative_dataset_path_and_names_what_changed(dataset, reference, tmp_path, monkeypatch):
    """A run saved with a relative dataset path (before paths were stored absolute) still resumes from
    its directory: its checkpoints hash that string. A real change is refused with the field named."""
    import shutil

    import yaml

    from any2policy.train.commands import build_config

    run = tmp_path / "run"
    shutil.copytree(reference, run)
    saved = yaml.safe_load((run / "config.yaml").read_text())
    (tmp_path / "tiny.yaml").write_text(TINY)
    parser, _ = build_command_parser("train")
    monkeypatch.chdir(dataset.parent)
    saved["dataset"] = dataset.name  # as an older run wrote it
    (run / "config.yaml").write_text(yaml.safe_dump(saved))
    args = parser.parse_args(train_args(Path(dataset.name), run, tmp_path / "tiny.yaml", "--resume"))
    assert build_config(args).dataset == dataset.name

    saved["dataset"] = str(dataset)
    (run / "config.yaml").write_text(yaml.safe_dump(saved))
    with pytest.raises(ConfigError, match=r"different config .*differs from .*config.yaml: train\.optim\.lr: "):
        run_in_process(train_args(dataset, run, tmp_path / "tiny.yaml", "--resume", "--lr", "0.5"))
