"""`record-sim`: ROS 2 MCAP episodes that read back through the project's own readers."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from any2policy.cli import main
from any2policy.common.errors import ConfigError
from any2policy.data.messages import (
    AudioMsg,
    CameraInfoMsg,
    DepthMsg,
    ImageMsg,
    JointStateMsg,
    TextMsg,
    VectorMsg,
)
from any2policy.data.readers import open_recording
from any2policy.envs.record import (
    DEFAULT_TASKS,
    EpisodeRecorder,
    RecordConfig,
    episode_split,
    plan,
    record_suite,
)
from any2policy.envs.suite import SimConfig, make_env
from any2policy.envs.tasks import MT10
from any2policy.envs.teleop import TeleopConfig

pytestmark = pytest.mark.xdist_group("sim")
TINY = SimConfig(width=64, height=64)


def _metadata(path: Path) -> dict[str, str]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "episode":
                return dict(m.metadata)
    raise AssertionError(f"{path}: no episode metadata")


def _decoded(path: Path) -> list[tuple]:
    """Every message as comparable plain data."""
    out = []
    for stream, t, msg in open_recording(path).messages():
        payload = {k: (v.tobytes() if isinstance(v, np.ndarray) else v) for k, v in vars(msg).items()}
        out.append((stream, t, type(msg).__name__, repr(sorted(payload.items()))))
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """drawer-open x 2 and reach-blue x 1, noisy operator (the default), 64x64, through the CLI."""
    out = tmp_path_factory.mktemp("rec")
    rc = main(["record-sim", "--tasks", "drawer-open", "--episodes", "2", "--resolution", "64", "--out", str(out), "-q"])
    assert rc == 0
    rc = main(["record-sim", "--tasks", "reach-blue", "--episodes", "1", "--resolution", "64", "--out", str(out / "b"),
               "-q"])
    assert rc == 0
    return out


def test_episode_has_every_topic_at_its_rate(recorded):
    path = recorded / "drawer-open_ep000.mcap"
    by_topic: dict[str, list] = {}
    for stream, t, msg in open_recording(path).messages():
        by_topic.setdefault(stream, []).append((t, msg))
    types = {"/camera/scene/image_raw": ImageMsg, "/camera/gripper/image_raw": ImageMsg,
             "/camera/scene/depth": DepthMsg, "/camera/scene/camera_info": CameraInfoMsg,
             "/joint_states": JointStateMsg, "/ee_pose": VectorMsg, "/cmd": VectorMsg,
             "/instruction": TextMsg, "/instruction_audio/audio": AudioMsg}
    for topic, cls in types.items():
        assert topic in by_topic and all(isinstance(m, cls) for _, m in by_topic[topic]), topic
    rate = lambda topic: (len(by_topic[topic]) - 1) / ((by_topic[topic][-1][0] - by_topic[topic][0][0]) / 1e9)
    assert rate("/camera/scene/image_raw") == pytest.approx(20, rel=1e-6)
    assert rate("/joint_states") == pytest.approx(100, rel=1e-6)
    assert len(by_topic["/cmd"]) == len(by_topic["/camera/scene/image_raw"])
    img = by_topic["/camera/scene/image_raw"][0][1].pixels
    depth = by_topic["/camera/scene/depth"][0][1].depth_m
    assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and depth.shape == (64, 64)
    assert 0.5 < np.median(depth[depth > 0]) < 3.0
    info = by_topic["/camera/scene/camera_info"][0][1]
    fovy = 2 * np.degrees(np.arctan(0.5 * info.height / info.K[1, 1]))
    assert fovy == pytest.approx(45.0)  # Meta-World's corner3 fovy
    js = by_topic["/joint_states"][0][1]
    assert js.name[:2] == ["right_j0", "right_j1"] and len(js.position) == 9
    audio = by_topic["/instruction_audio/audio"][0][1]
    assert audio.sample_rate == 16000 and len(audio.samples) > 8000  # > 0.5 s of speech
    meta = _metadata(path)
    assert by_topic["/instruction"][0][1].text == meta["instruction"]
    assert meta["task"] == "drawer-open" and meta["family"] == "mt10" and meta["metaworld_version"] == "3.1.1"
    assert set(json.loads(meta["init_positions"])) >= {"object", "goal", "reset_vector"}
    assert json.loads(meta["teleop"])["noise_std"] == 0.1
    # the episode ends a little after success, long before Meta-World's 500-step limit
    steps, success_step = int(meta["steps"]), int(meta["success_step"])
    assert meta["success"] == "true" and steps - success_step == SimConfig().post_success_steps


def test_same_seed_same_recording_and_different_seeds_differ(recorded, tmp_path):
    again = tmp_path / "again"
    main(["record-sim", "--tasks", "drawer-open", "--episodes", "1", "--resolution", "64", "--out", str(again), "-q"])
    a, b = recorded / "drawer-open_ep000.mcap", again / "drawer-open_ep000.mcap"
    assert _decoded(a) == _decoded(b)
    assert a.read_bytes() == b.read_bytes()
    m0, m1 = _metadata(a), _metadata(recorded / "drawer-open_ep001.mcap")
    assert json.loads(m0["init_positions"])["object"] != json.loads(m1["init_positions"])["object"]
    assert m0["seed"] != m1["seed"] and (m0["split"], m1["split"]) == ("train", "test")


def test_manifest_lists_every_episode(recorded):
    manifest = json.loads((recorded / "suite.json").read_text())
    assert [e["path"] for e in manifest["episodes"]] == ["drawer-open_ep000.mcap", "drawer-open_ep001.mcap"]
    assert manifest["config"]["teleop"]["noise_std"] == 0.1
    fam = _metadata(recorded / "b" / "reach-blue_ep000.mcap")
    assert fam["family"] == "reach-colors" and fam["goal"] == "blue cube" and "blue cube" in fam["instruction"]
    assert {"target_yellow", "target_blue", "target_green"} <= set(json.loads(fam["init_positions"]))


def test_failed_demos_are_flagged(tmp_path):
    cfg = RecordConfig(sim=replace(TINY, max_steps=3), audio=False)
    results = record_suite(tmp_path, ["door-open"], 1, cfg)
    assert [r.success for r in results] == [False]
    meta = _metadata(tmp_path / results[0].path)
    assert meta["success"] == "false" and meta["steps"] == "3"
    assert json.loads((tmp_path / "suite.json").read_text())["episodes"][0]["success"] is False


def test_resume_keeps_finished_episodes(tmp_path):
    cfg = RecordConfig(sim=TINY, teleop=TeleopConfig.clean(), audio=False)
    record_suite(tmp_path, ["reach-green"], 1, cfg)
    first = (tmp_path / "reach-green_ep000.mcap").stat().st_mtime_ns
    results = record_suite(tmp_path, ["reach-green"], 2, cfg, resume=True)
    assert (tmp_path / "reach-green_ep000.mcap").stat().st_mtime_ns == first
    assert [r.index for r in results] == [0, 1]


def test_clean_experts_succeed_on_every_default_task(tmp_path):
    """Every default task recorded with the clean expert (no cameras: physics, commands and success flags).

    MT10: 2 episodes each, all must succeed; families: 1 episode per goal here (their >= 90 % over 12
    episodes per family is tests/test_sim_env.py::test_family_expert_reaches_the_asked_target).
    """
    cfg = RecordConfig(sim=SimConfig(cameras=(), depth_cameras=()), teleop=TeleopConfig.clean(), audio=False)
    flags: dict[str, list[bool]] = {}
    for task in DEFAULT_TASKS:
        recorder = EpisodeRecorder(cfg)  # one scene in memory at a time
        try:
            for job in plan([task], 2 if task in MT10 else 1, 0):
                recorder.record(job.task, job.index, job.seed, job.split, tmp_path / job.file)
                flags.setdefault(task, []).append(_metadata(tmp_path / job.file)["success"] == "true")
        finally:
            recorder.close()
    failed = {k: v for k, v in flags.items() if not all(v)}
    assert not {k for k in failed if k in MT10}, failed
    assert sum(map(sum, flags.values())) >= 0.9 * sum(map(len, flags.values())), failed


def test_episode_split_is_7_1_2():
    splits = [episode_split(i, 20) for i in range(20)]
    assert splits.count("train") == 14 and splits.count("val") == 2 and splits.count("test") == 4
    assert [episode_split(i, 2) for i in range(2)] == ["train", "test"]
    assert make_env("reach", 0, TINY, render=False).instruction_text != ""


def test_unknown_task_is_one_clear_line(tmp_path, capsys):
    assert main(["record-sim", "--tasks", "drawer-opne", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown task 'drawer-opne'" in err[0] and "drawer-open" in err[0]
    assert not list(tmp_path.glob("*.mcap"))


def test_teleoperator_expert_labels_record_the_expert_while_the_arm_gets_the_command():
    """`label="expert"` (DART): the arm is sent the imperfect command (a pause here), the log gets the
    expert's action for the same observation; `label="command"` logs what was sent."""
    from any2policy.envs.teleop import Teleoperator

    expert = lambda obs: np.array([0.5, -2.0, 0.25, 1.0])
    always_pause = dict(noise_std=0.0, pause_prob=1.0, correction_prob=0.0)
    op = Teleoperator(expert, TeleopConfig(**always_pause, label="expert"), seed=0)
    sent = op.act(None)
    np.testing.assert_array_equal(sent[:3], 0.0)  # the arm pauses
    np.testing.assert_array_equal(op.recorded, np.float32([0.5, -1.0, 0.25, 1.0]))  # the label does not
    op = Teleoperator(expert, TeleopConfig(**always_pause), seed=0)
    sent = op.act(None)
    np.testing.assert_array_equal(op.recorded, sent)
    with pytest.raises(ValueError, match="label"):
        TeleopConfig(label="clean")


def test_expert_labels_change_the_logged_commands_not_the_motion(tmp_path):
    """Same seed, both labels: identical joint trajectories (the arm got the same commands), different
    logged /cmd wherever the operator was off the expert (noise, pauses, drifts)."""
    sim = SimConfig(cameras=(), depth_cameras=())
    logs = {}
    for label in ("command", "expert"):
        out = tmp_path / label
        record_suite(out, ["reach-blue"], 1, RecordConfig(sim=sim, teleop=TeleopConfig(label=label), audio=False))
        msgs = list(open_recording(out / "reach-blue_ep000.mcap").messages())
        logs[label] = ([m.position.tobytes() for s, _, m in msgs if s == "/joint_states"],
                       np.stack([m.values for s, _, m in msgs if s == "/cmd"]))
        assert json.loads(_metadata(out / "reach-blue_ep000.mcap")["teleop"])["label"] == label
    assert logs["command"][0] == logs["expert"][0]
    cmd, exp = logs["command"][1], logs["expert"][1]
    assert cmd.shape == exp.shape and np.abs(cmd - exp)[:, :3].max() > 0.05


def test_resume_after_a_kill_keeps_episodes_and_refuses_another_config(tmp_path):
    """A run killed before writing its manifest keeps every finished episode; an episode recorded with
    another operator or seed is an error naming the file and what differs, not mixed in silently."""
    cfg = RecordConfig(sim=TINY, teleop=TeleopConfig.clean(), audio=False)
    record_suite(tmp_path, ["reach-green"], 1, cfg)
    (tmp_path / "suite.json").unlink()  # as if killed after the episode, before the manifest
    first = (tmp_path / "reach-green_ep000.mcap").stat().st_mtime_ns
    results = record_suite(tmp_path, ["reach-green"], 2, cfg, resume=True)
    assert (tmp_path / "reach-green_ep000.mcap").stat().st_mtime_ns == first
    assert [(r.index, r.success) for r in results] == [(0, True), (1, True)]
    assert json.loads((tmp_path / "suite.json").read_text())["episodes"][0]["steps"] == results[0].steps > 0

    noisy = replace(cfg, teleop=TeleopConfig())
    with pytest.raises(ConfigError, match=r"reach-green_ep000\.mcap: recorded with another configuration.*teleop\."):
        record_suite(tmp_path, ["reach-green"], 2, noisy, resume=True)
    with pytest.raises(ConfigError, match=r"reach-green_ep000\.mcap: recorded as task 'reach-green' seed 1000000"):
        record_suite(tmp_path, ["reach-green"], 2, cfg, seed=1, resume=True)
    # a file that cannot be read is recorded again; the others are kept
    (tmp_path / "reach-green_ep001.mcap").write_bytes(b"not an mcap")
    record_suite(tmp_path, ["reach-green"], 2, cfg, resume=True)
    assert _metadata(tmp_path / "reach-green_ep001.mcap")["episode_index"] == "1"
    assert (tmp_path / "reach-green_ep000.mcap").stat().st_mtime_ns == first
    # another --episodes moves the splits (ep001: test of 2, train of 3), and files it does not plan
    # would join the dataset at convert: both refused
    with pytest.raises(ConfigError, match=r"reach-green_ep001\.mcap: recorded in the 'test' split, .*'train'"):
        record_suite(tmp_path, ["reach-green"], 3, cfg, resume=True)
    with pytest.raises(ConfigError, match=r"1 recording\(s\) this run does not plan, e\.g\. reach-green_ep001\.mcap"):
        record_suite(tmp_path, ["reach-green"], 1, cfg, resume=True)


def test_resume_reads_a_setting_added_since_a_file_was_recorded_at_its_default(tmp_path, monkeypatch):
    """Files recorded before `sim.operator` existed resume with the default operator (their behaviour)
    and are refused with another one."""
    cfg = RecordConfig(sim=TINY, teleop=TeleopConfig.clean(), audio=False)
    current = RecordConfig.fingerprint

    def older(self):  # the fingerprint as it was written before the operator setting
        d = json.loads(current(self))
        del d["sim"]["operator"]
        return json.dumps(d, sort_keys=True)

    monkeypatch.setattr(RecordConfig, "fingerprint", older)
    record_suite(tmp_path, ["reach-green"], 1, cfg)
    monkeypatch.setattr(RecordConfig, "fingerprint", current)
    assert "operator" not in json.loads(_metadata(tmp_path / "reach-green_ep000.mcap")["record_config"])["sim"]
    first = (tmp_path / "reach-green_ep000.mcap").stat().st_mtime_ns
    record_suite(tmp_path, ["reach-green"], 1, cfg, resume=True)
    assert (tmp_path / "reach-green_ep000.mcap").stat().st_mtime_ns == first
    with pytest.raises(ConfigError, match=r"another configuration than this run asks for \(sim\.operator: 'metaworld' -> 'smooth'"):
        record_suite(tmp_path, ["reach-green"], 1, replace(cfg, sim=replace(TINY, operator="smooth")), resume=True)


def test_record_sim_operator_flag_records_the_smooth_push(tmp_path):
    """`record-sim --operator smooth` records push by the funnel operator and says so in every episode."""
    from any2policy.envs.operators import funnel_push

    assert main(["record-sim", "--tasks", "push-blue", "--episodes", "1", "--resolution", "32", "--cameras", "scene",
                 "--no-depth", "--no-audio", "--clean", "--operator", "smooth", "--out", str(tmp_path), "-q"]) == 0
    meta = _metadata(tmp_path / "push-blue_ep000.mcap")
    assert json.loads(meta["record_config"])["sim"]["operator"] == "smooth" and meta["success"] == "true"
    assert meta["expert"] == "any2policy.envs.operators.funnel_push"
    env = make_env("push-blue", 0, SimConfig(cameras=(), depth_cameras=(), operator="smooth"), render=False)
    obs = env.reset(seed=int(meta["seed"]), split=meta["split"])
    np.testing.assert_array_equal(env.expert_action(obs), funnel_push(obs.privileged))
    cmds = [msg for stream, _, msg in open_recording(tmp_path / "push-blue_ep000.mcap").messages() if stream == "/cmd"]
    np.testing.assert_allclose(np.asarray(cmds[0].values, np.float32), funnel_push(obs.privileged), atol=1e-6)
    env.close()


@pytest.mark.parametrize("rule,change", [("split_rule", "'whole-vector' -> 'per-part'"),
                                         ("layout_rule", "'separation' -> 'clear-path'")])
def test_resume_refuses_files_recorded_under_an_old_rule(tmp_path, monkeypatch, rule, change):
    """Files recorded before a rule was named used the old one: a layout split on the whole reset vector
    (a training target could start in what is now a test cell), or family layouts without clear paths.
    They are not resumed into one dataset with new ones; nor are files without any fingerprint."""
    from any2policy.envs import record

    cfg = RecordConfig(sim=TINY, teleop=TeleopConfig.clean(), audio=False)
    current = RecordConfig.fingerprint

    def before_the_rule(self):
        d = json.loads(current(self))
        del d[rule]
        return json.dumps(d, sort_keys=True)

    monkeypatch.setattr(RecordConfig, "fingerprint", before_the_rule)
    record_suite(tmp_path, ["reach-green"], 1, cfg)
    monkeypatch.setattr(RecordConfig, "fingerprint", current)
    with pytest.raises(ConfigError, match=r"reach-green_ep000\.mcap: recorded with another configuration.*" + change):
        record_suite(tmp_path, ["reach-green"], 1, cfg, resume=True)

    written = record.episode_metadata

    def without_fingerprint(*args, **kw):
        meta = written(*args, **kw)
        meta.pop("record_config")
        return meta

    monkeypatch.setattr(record, "episode_metadata", without_fingerprint)
    record_suite(tmp_path / "older", ["reach-green"], 1, cfg)
    monkeypatch.setattr(record, "episode_metadata", written)
    with pytest.raises(ConfigError, match=r"reach-green_ep000\.mcap: recorded before split rule 'per-part'"):
        record_suite(tmp_path / "older", ["reach-green"], 1, cfg, resume=True)
    record_suite(tmp_path / "new", ["reach-green"], 1, cfg)  # this rule's own files are kept
    first = (tmp_path / "new" / "reach-green_ep000.mcap").stat().st_mtime_ns
    record_suite(tmp_path / "new", ["reach-green"], 1, cfg, resume=True)
    assert (tmp_path / "new" / "reach-green_ep000.mcap").stat().st_mtime_ns == first
