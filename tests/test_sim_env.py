"""The simulated suite's environments: cameras, depth, positions, families, several envs per process."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from any2policy.common.errors import ConfigError
from any2policy.common.mujoco_setup import setup_mujoco
from any2policy.envs.positions import PositionSampler, cell_split, layout_split
from any2policy.envs.render import camera_extrinsics
from any2policy.envs.suite import CAMERAS, SimConfig, make_env, sample_positions
from any2policy.envs.tasks import FAMILIES, SUITE_DIR, TASKS, family_tasks

setup_mujoco()  # before importing mujoco (any2policy.envs did it already; explicit for readers)
import mujoco

pytestmark = pytest.mark.xdist_group("sim")
SMALL = SimConfig(width=96, height=96)


def _blob_centroid(rgb: np.ndarray, target) -> np.ndarray | None:
    """(row, col) centre of the pixels of a target's colour, or None if fewer than 4.

    Rules on the channels rather than distance to the geom's rgba: lit faces come out brighter or
    darker than the material colour, but their dominant channels stay the same.
    """
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    mask = {"yellow": (r > 150) & (g > 120) & (b < 80),
            "blue": (b > r + 60) & (b > g + 40),
            "green": (g > r + 40) & (g > b + 40)}[target.colour]
    rows, cols = np.nonzero(mask)
    return None if len(rows) < 4 else np.array([rows.mean(), cols.mean()])


def _project(env, cam: str, xyz: np.ndarray) -> np.ndarray:
    """World point -> (row, col) through the env's K and the camera's optical->world extrinsics."""
    T = camera_extrinsics(env.model, env.data, CAMERAS[cam])
    p = np.linalg.inv(T) @ np.append(xyz, 1.0)
    u, v, w = env.K[cam] @ p[:3]
    return np.array([v / w, u / w])


@pytest.fixture(scope="module")
def reach_env():
    env = make_env("reach-blue", 5, SMALL)
    yield env
    env.close()


def test_images_upright_on_a_known_layout(reach_env):
    """Targets stacked in z must appear stacked upwards; every blob sits where geometry projects it."""
    env = reach_env
    env.reset()
    fam = FAMILIES["reach-colors"]
    placed = {"yellow": (0.0, 0.8, 0.35), "blue": (0.0, 0.8, 0.06), "green": (0.2, 0.7, 0.2)}
    for colour, pos in placed.items():
        env.model.geom(f"target_{colour}").pos = pos
    mujoco.mj_forward(env.model, env.data)
    rgb, _ = env.renderer.render(env.data, CAMERAS["scene"])
    blobs = {t.colour: _blob_centroid(rgb, t) for t in fam.targets}
    assert all(b is not None for b in blobs.values()), blobs
    assert blobs["yellow"][0] < blobs["blue"][0] - 10, "higher target must be higher in the image (upright)"
    for colour, pos in placed.items():  # no mirror, right intrinsics and extrinsics
        np.testing.assert_allclose(blobs[colour], _project(env, "scene", np.asarray(pos)), atol=2.5)


def test_depth_is_metric_distance_along_the_axis(reach_env):
    """Rendered depth equals ray-cast geometry (mj_ray) to the table, robot and scene, in metres."""
    env = reach_env
    obs = env.reset()
    depth, K = obs.depth["scene"], obs.K["scene"]
    cid = env.model.camera(CAMERAS["scene"]).id
    T = camera_extrinsics(env.model, env.data, CAMERAS["scene"])
    errs = []
    geomid = np.zeros(1, np.int32)
    for r in range(4, depth.shape[0], 9):
        for c in range(4, depth.shape[1], 9):
            ray_opt = np.linalg.inv(K) @ np.array([c, r, 1.0])  # optical frame, z = 1
            ray_world = T[:3, :3] @ (ray_opt / np.linalg.norm(ray_opt))
            dist = mujoco.mj_ray(env.model, env.data, env.data.cam_xpos[cid], ray_world, None, 1, -1, geomid)
            if dist > 0 and depth[r, c] > 0:
                errs.append(abs(dist / np.linalg.norm(ray_opt) - depth[r, c]))
    errs = np.array(errs)
    assert len(errs) > 50
    # Pixel centres vs geometry edges differ on a few pixels; the bulk must agree to the millimetre.
    assert np.median(errs) < 1e-3 and np.quantile(errs, 0.8) < 5e-3, (np.median(errs), np.quantile(errs, 0.8))
    assert 0.8 < np.median(depth[depth > 0]) < 2.5  # the table is ~1-2 m from corner3


def test_recipe_extrinsics_match_the_scene_camera(reach_env):
    recipe = yaml.safe_load((SUITE_DIR / "recipe.yaml").read_text())
    T = camera_extrinsics(reach_env.model, reach_env.data, CAMERAS["scene"])
    np.testing.assert_allclose(np.array(recipe["pointcloud"]["extrinsics"]), T, atol=1e-5)


def _frames(task: str, seed: int, n: int, other=None) -> list[np.ndarray]:
    env = make_env(task, seed, SMALL)
    obs, frames = env.reset(), []
    if other is not None:
        other.reset()
    frames.append(obs.images["scene"])
    for _ in range(n):
        obs, _, _ = env.step(env.expert_action(obs))
        if other is not None:  # the other env renders between this env's renders
            other.step(other.expert_action())
        frames.append(np.concatenate([obs.images["scene"], obs.images["gripper"]]))
    env.close()
    return frames


def test_two_interleaved_envs_render_the_same_frames_as_each_alone():
    alone = _frames("drawer-open", 3, 3)
    other = make_env("push-blue", 4, SMALL)
    together = _frames("drawer-open", 3, 3, other=other)
    other.close()
    for a, b in zip(alone, together):
        np.testing.assert_array_equal(a, b)


def test_reused_env_replays_a_fresh_episode(reach_env):
    fresh = make_env("reach-blue", 11, SMALL)
    f0 = fresh.reset()
    fresh.close()
    reach_env.reset(seed=99)
    r0 = reach_env.reset(seed=11)
    np.testing.assert_array_equal(f0.images["scene"], r0.images["scene"])
    np.testing.assert_array_equal(f0.state, r0.state)


def test_positions_are_fresh_per_seed_and_split_disjoint():
    a, b = sample_positions("push", "train", 1), sample_positions("push", "train", 2)
    assert a["object"] != b["object"] and a["goal"] != b["goal"]
    assert sample_positions("push", "train", 1) == a  # reproducible
    env = make_env("drawer-open", 0, render=False)
    low, high = env.mw.reset_space()
    env.close()
    for split in ("train", "val", "test"):
        s = PositionSampler(low, high, split, "drawer-open", 0)
        draws = [s.draw() for _ in range(50)]
        assert all(layout_split(v, s.cells) == split for v in draws)
        assert len({float(v[0]) for v in draws}) == 50  # fresh positions, not 50 presets
    ((_, cell_m),) = PositionSampler(low, high, "train", "drawer-open", 0).cells
    cells = {split: {tuple(np.floor(PositionSampler(low, high, split, "drawer-open", k).draw() / cell_m).astype(int))
                     for k in range(60)} for split in ("train", "test")}
    assert len(cells["test"]) > 5 and not cells["train"] & cells["test"]


def test_multi_goal_targets_are_split_one_by_one():
    """A test layout's object and every target lie in cells no training layout's object or target can
    occupy (hashing the whole 12-D vector left test targets ~1 cm from training ones)."""
    env = make_env("reach-blue", 0, render=False)
    low, high = env.mw.reset_space()
    env.close()
    assert low.size == 12  # object + 3 targets
    draw = {split: [PositionSampler(low, high, split, "reach-colors", k).draw() for k in range(40)]
            for split in ("train", "val", "test")}
    ((_, obj_m), *target_cells) = PositionSampler(low, high, "test", "reach-colors", 0).cells
    assert len(target_cells) == 3 and len({m for _, m in target_cells}) == 1  # one grid for every target
    cell_m = target_cells[0][1]

    def target_cells_of(split):
        return {tuple(np.floor(v[3 * k:3 * k + 3] / cell_m).astype(int)) for v in draw[split] for k in (1, 2, 3)}

    train, test = target_cells_of("train"), target_cells_of("test")
    assert len(test) > 10 and not train & test
    for split, vecs in draw.items():
        assert all(cell_split(v[3 * k:3 * k + 3], m) == split
                   for v in vecs for k, m in zip(range(4), (obj_m, cell_m, cell_m, cell_m)))
    # the nearest training target to each test target is at least one cell edge away on some axis
    tr = np.array([v[3 * k:3 * k + 3] for v in draw["train"] for k in (1, 2, 3)])
    te = np.array([v[3 * k:3 * k + 3] for v in draw["test"] for k in (1, 2, 3)])
    same_cell = np.all(np.floor(te[:, None] / cell_m) == np.floor(tr[None] / cell_m), axis=-1)
    assert not same_cell.any()
    sampler = PositionSampler(low, high, "val", "reach-colors", 5)
    assert layout_split(sampler.draw(), sampler.cells) == "val"  # a four-part val layout is cheap to draw


def test_family_scenes_do_not_leak_the_goal():
    """Test episodes: the same first frame whichever goal is asked (one layout per seed). With
    `train_layouts="task"` training episodes draw a layout per task. Every seed shows all targets."""
    from dataclasses import replace

    fam = FAMILIES["push-colors"]
    firsts = {"test": [], "train": []}
    for task in family_tasks("push-colors"):
        env = make_env(task, 21, replace(SMALL, train_layouts="task"))
        for split, frames in firsts.items():
            frames.append(env.reset(seed=21, split=split).images["scene"])
        if task.endswith("yellow"):
            for seed in (22, 23, 24):
                rgb = env.reset(seed=seed, split="test").images["scene"]
                assert all(_blob_centroid(rgb, t) is not None for t in fam.targets), seed
        env.close()
    for img in firsts["test"][1:]:
        np.testing.assert_array_equal(firsts["test"][0], img)
    train = firsts["train"]
    assert all(not np.array_equal(train[i], train[j]) for i in range(3) for j in range(i + 1, 3))


def test_shared_training_layouts_show_each_scene_once_per_goal():
    """`train_layouts="family"` (the default): a training seed gives one scene for every goal (the demos then
    differ only in the instruction); "task" draws per goal. Test scenes are shared either way."""
    from dataclasses import replace

    shared, per_task = replace(SMALL, train_layouts="family"), replace(SMALL, train_layouts="task")
    assert SimConfig().train_layouts == "family"
    firsts = {"family": [], "task": [], "test": []}
    for task in family_tasks("reach-colors"):
        for cfg, runs in ((shared, (("family", "train"), ("test", "test"))), (per_task, (("task", "train"),))):
            env = make_env(task, 5, cfg)
            for key, split in runs:
                firsts[key].append(env.reset(seed=5, split=split).images["scene"])
            env.close()
    for key in ("family", "test"):
        for img in firsts[key][1:]:
            np.testing.assert_array_equal(firsts[key][0], img)
    assert not np.array_equal(firsts["task"][0], firsts["task"][1])
    assert not np.array_equal(firsts["family"][0], firsts["test"][0])  # train and test cells never meet
    with pytest.raises(ConfigError, match="train_layouts"):
        SimConfig(train_layouts="episode")


@pytest.mark.parametrize("family,operator", [(f, "metaworld") for f in FAMILIES] + [("push-colors", "smooth")])
def test_family_expert_reaches_the_asked_target(family, operator):
    """Clean scripted expert, 3 goals x 4 seeds: >= 90 % success, and it ends at the asked target."""
    fam, hits, n = FAMILIES[family], 0, 0
    for task in family_tasks(family):
        env = make_env(task, 0, SimConfig(cameras=(), depth_cameras=(), operator=operator), render=False)
        for seed in range(4):
            obs = env.reset(seed=seed)
            targets = env.mw.target_positions()
            while True:
                obs, _, done = env.step(env.expert_action(obs))
                if done:
                    break
            moved = env.mw.tcp_center if fam.base == "reach" else obs.privileged[4:7]
            d = np.linalg.norm((targets - moved)[:, :2], axis=1)
            hits += env.succeeded and int(np.argmin(d)) == TASKS[task].goal_index
            n += 1
        env.close()
    assert hits / n >= 0.9, f"{family}: {hits}/{n}"


def test_smooth_push_operator_acts_continuously_near_the_puck():
    """Meta-World's push expert flips its vertical action across the 2 cm line around the puck (up to 20 cm
    on one side, down on the other); the funnel operator's action hardly changes there. Both grasp and
    carry the same way once the hand is on the puck."""
    from metaworld.policies import ENV_POLICY_MAP

    from any2policy.envs.operators import funnel_push

    stock = ENV_POLICY_MAP["push-v3"]()
    puck, goal = np.array([0.0, 0.6, 0.02]), np.array([0.1, 0.8, 0.02])

    def obs(hand):
        o = np.zeros(39)
        o[:3], o[4:7], o[-3:] = hand, puck, goal
        return o

    grasp = puck + np.array([-0.005, 0.0, 0.0])
    inside, outside = grasp + [0.0195, 0.0, 0.06], grasp + [0.0205, 0.0, 0.06]  # 1 mm apart, 6 cm above
    jump = {name: np.abs(np.clip(f(obs(inside)), -1, 1) - np.clip(f(obs(outside)), -1, 1))[:3].max()
            for name, f in (("stock", stock.get_action), ("funnel", funnel_push))}
    assert jump["stock"] > 1.0 and jump["funnel"] < 0.05, jump
    on = grasp + [0.005, 0.0, 0.03]
    np.testing.assert_allclose(funnel_push(obs(on)), np.clip(stock.get_action(obs(on)), -1, 1), atol=1e-6)
    with pytest.raises(ConfigError, match="operator"):
        SimConfig(operator="human")


def test_reach_operator_aims_the_fingertips_not_the_hand_body():
    """The suite's reach operator ends its demo with the fingertips (where success is measured) ~1 cm
    from the goal; Meta-World's own reach expert, which steers the hand body, stays on the 5 cm rim."""
    env = make_env("reach-green", 0, render=False)
    end = {}
    for name, act in (("suite", lambda obs: env.expert_action(obs)), ("stock", lambda obs: env._expert.get_action(obs.privileged))):
        end[name] = []
        for seed in range(3):
            obs = env.reset(seed=seed)
            while True:
                obs, _, done = env.step(act(obs))
                if done:
                    break
            assert env.succeeded, (name, seed)
            end[name].append(float(np.linalg.norm(env.mw.tcp_center - env.mw._target_pos)))
    env.close()
    assert max(end["suite"]) < 0.02 and min(end["stock"]) > 0.04, end


def test_ignoring_the_instruction_fails_the_family():
    """An expert that always reaches the yellow ball succeeds on reach-yellow and never on reach-blue."""
    wins = {}
    for task in ("reach-yellow", "reach-blue"):
        env, wins[task] = make_env(task, 0, render=False), 0
        for seed in range(4):
            obs = env.reset(seed=seed)
            yellow = env.mw.target_positions()[0]
            while True:
                fooled = obs.privileged.copy()
                fooled[36:39] = yellow  # the goal slot the expert steers to
                obs, _, done = env.step(env._expert.get_action(fooled))
                if done:
                    break
            wins[task] += env.succeeded
        env.close()
    assert wins == {"reach-yellow": 4, "reach-blue": 0}


def test_family_layouts_leave_a_clear_straight_path_to_every_target():
    """`FamilySpec.clear_path`: on every drawn layout the straight xy path to each target (from the hand's
    start for reach, the puck's for push) passes the other targets farther than the success radius; the
    rule itself refuses a layout whose path runs through a target."""
    from any2policy.envs.families import clear_paths

    start = np.array([0.0, 0.6])
    assert not clear_paths(start, np.array([[0.0, 0.75], [0.0, 0.9]]), 0.07)  # the second path crosses the first
    assert clear_paths(start, np.array([[-0.15, 0.8], [0.15, 0.8]]), 0.07)
    for task in ("reach-blue", "push-blue"):
        env = make_env(task, 0, SMALL, render=False)
        fam = env.task.family_spec
        for split in ("train", "test"):
            for seed in range(12):
                env.reset(seed=seed, split=split)
                layout = env.mw.layout
                targets = layout[3:].reshape(-1, 3)[:, :2]
                begin = layout[:2] if fam.on_table else np.asarray(env.mw.hand_init_pos)[:2]
                for j, goal in enumerate(targets):
                    v = goal - begin
                    for k, other in enumerate(targets):
                        if k != j:
                            t = np.clip((other - begin) @ v / (v @ v), 0, 1)
                            assert np.linalg.norm(other - (begin + t * v)) >= fam.clear_path > 0.05
        env.close()


def _expert_rollout(task: str, seed: int, cfg: SimConfig, render: bool, steps: int):
    """(qpos per control step [steps, nq], scene frames or None) of the scripted expert."""
    env = make_env(task, seed, cfg, render=render)
    obs = env.reset()
    qpos, frames = [], []
    for _ in range(steps):
        obs, _, _ = env.step(env.expert_action(obs))
        qpos.append(env.data.qpos.copy())
        if render:
            frames.append(obs.images["scene"])
    env.close()
    return np.stack(qpos), frames


def test_simplified_render_meshes_leave_physics_bit_identical_and_images_close():
    """The renderer's mesh simplification touches no physics: the expert's contact-rich push gives the
    same qpos to the last bit as an env that never made a renderer (its fingers hold the puck from about
    step 10 on); frames stay close to the full meshes'."""
    steps = 40
    fast = SimConfig(width=96, height=96, mesh_faces=800)
    q_ref, _ = _expert_rollout("push-blue", 2, fast, render=False, steps=steps)
    q_fast, f_fast = _expert_rollout("push-blue", 2, fast, render=True, steps=steps)
    np.testing.assert_array_equal(q_ref, q_fast)
    _, f_full = _expert_rollout("push-blue", 2, SimConfig(width=96, height=96, mesh_faces=0), render=True, steps=steps)
    diff = np.abs(np.stack(f_fast).astype(int) - np.stack(f_full).astype(int))
    assert 0 < diff.mean() < 2.0, diff.mean()  # a coarser arm, not a different scene
    assert (diff.max(-1) > 40).mean() < 0.03  # few pixels change by more than a shade


def test_simplify_render_meshes_keeps_vertices_and_indexes_them():
    from any2policy.envs import render
    from any2policy.envs.render import simplify_render_meshes

    env = make_env("drawer-open", 0, SMALL, render=False)
    m = env.model
    before = {k: getattr(m, k).copy() for k in ("mesh_vert", "mesh_normal", "mesh_facenum", "mesh_graph")}
    assert simplify_render_meshes(m, 0) == before["mesh_facenum"].sum()  # 0 = untouched
    total = simplify_render_meshes(m, 500)
    assert total < before["mesh_facenum"].sum() / 4
    for k in ("mesh_vert", "mesh_normal", "mesh_graph"):
        np.testing.assert_array_equal(getattr(m, k), before[k])
    for mid in range(m.nmesh):
        nf, fa = m.mesh_facenum[mid], m.mesh_faceadr[mid]
        assert nf <= max(500, before["mesh_facenum"][mid]) and nf > 0
        faces, normals = m.mesh_face[fa:fa + nf], m.mesh_facenormal[fa:fa + nf]
        assert faces.min() >= 0 and faces.max() < m.mesh_vertnum[mid]
        assert normals.min() >= 0 and normals.max() < m.mesh_normalnum[mid]
    again = make_env("drawer-open", 0, SMALL, render=False).model
    render._SIMPLIFIED.clear()  # decimate again rather than reuse the cache: the result is deterministic
    simplify_render_meshes(again, 500)
    np.testing.assert_array_equal(again.mesh_face, m.mesh_face)
    env.close()
