"""Scenes, pose graph, caches, bad input, resources."""

from __future__ import annotations

import functools
import gc
import json
import os
import warnings
from collections import deque

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest

from hiem_envs.grid import N_ACTIONS
from hiem_envs.scenes import PRESETS, SceneSpec, generate_scene
from hiem_envs.scenes.catalogue import LABEL_IDS

from .conftest import tiny_spec


# -- scenes -----------------------------------------------------------------------------------
def test_presets_sizes():
    studio, apartment, house = PRESETS["studio"](), PRESETS["apartment"](), PRESETS["house"]()
    assert len(studio.rooms) == 1
    assert len(apartment.rooms) >= 3 and len(apartment.targets) >= 6
    assert len(house.rooms) >= 5
    assert {r.type for r in apartment.rooms} >= {"living_room", "kitchen", "bedroom"}


@pytest.mark.parametrize("seed", [0, 1, 5, 11])
def test_seed_generates_the_same_house(seed):
    a, b = generate_scene(seed), generate_scene(seed)
    assert a == b and a.to_json() == b.to_json()
    assert a != generate_scene(seed + 100)
    assert 3 <= len(a.rooms) <= 6 and a.targets


def _center(spec: SceneSpec, label: str) -> np.ndarray:
    obj = next(o for o in spec.objects if o.label == label)
    return np.mean([part.pos[:2] for part in obj.parts], axis=0)


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_living_room_relations(seed):
    spec = generate_scene(seed)
    tv, sofa, table = _center(spec, "television"), _center(spec, "sofa"), _center(spec, "coffee_table")
    music = _center(spec, "music_player")
    sofa_obj = next(o for o in spec.objects if o.label == "sofa")
    back = np.asarray(sofa_obj.parts[1].pos[:2])  # the sofa's back is its second part
    facing = sofa - back
    to_tv = tv - sofa
    assert np.dot(facing, to_tv) / (np.linalg.norm(facing) * np.linalg.norm(to_tv)) > 0.95  # the sofa faces the TV
    assert np.linalg.norm(to_tv) > 1.5
    # the coffee table stands between them, the music player beside the sofa
    assert np.linalg.norm(table - sofa) + np.linalg.norm(tv - table) < np.linalg.norm(to_tv) + 0.3
    assert np.linalg.norm(music - sofa) < 2.0


def test_scene_json_round_trip(tmp_path):
    spec = PRESETS["studio"]()
    assert SceneSpec.from_json(spec.to_json()) == spec
    path = tmp_path / "studio.json"
    spec.save(path)
    assert SceneSpec.load(path) == spec
    a = gym.make("ObjectSearch-v0", scene="studio")
    b = gym.make("ObjectSearch-v0", scene=str(path))
    try:
        oa, _ = a.reset(seed=4)
        ob, _ = b.reset(seed=4)
        for key in ("rgb", "segmentation", "depth"):
            assert np.array_equal(oa[key], ob[key])
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.pop("objects"), "missing the key 'objects'"),
        (lambda d: d.update(format="x"), "not a scene"),
        (lambda d: d["objects"][0].update(label="spaceship"), "unknown label 'spaceship'"),
        (lambda d: d["objects"][0]["parts"][0].update(shape="cone"), "unknown shape 'cone'"),
        (lambda d: d["objects"][0]["parts"][0].update(pos=[1, 2]), "pos must be a list of 3"),
        (lambda d: d.update(targets=["sofa_bed"]), "unknown target 'sofa_bed'"),
        (lambda d: d.update(targets=["piano"]), "not in the scene"),
    ],
)
def test_malformed_scene_json(tmp_path, mutate, message):
    data = PRESETS["studio"]().to_dict()
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=message):
        gym.make("ObjectSearch-v0", scene=str(path))


def test_unparsable_scene_json(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{"format": "hiem-scene", ')
    with pytest.raises(ValueError, match="malformed scene JSON"):
        gym.make("ObjectSearch-v0", scene=str(path))


# -- pose graph --------------------------------------------------------------------------------
def _brute_force_distance(grid, start: int, goals: np.ndarray) -> int:
    seen = {start: 0}
    queue = deque([start])
    while queue:
        u = queue.popleft()
        if goals[u]:
            return seen[u]
        for a in range(N_ACTIONS):
            v = int(grid.next_pose[u, a])
            if v not in seen:
                seen[v] = seen[u] + 1
                queue.append(v)
    return -1


def test_bfs_matches_brute_force(tiny_env):
    base = tiny_env.unwrapped
    for target in base.targets:
        goals = base.goal_masks[target]
        dist = base.distances[target]
        for start in range(base.grid.n_poses):
            assert dist[start] == _brute_force_distance(base.grid, start, goals)


def test_transitions_are_reversible(studio_env):
    nxt = studio_env.unwrapped.grid.next_pose
    poses = np.arange(len(nxt))
    for a, inverse in [(0, 1), (1, 0), (2, 3), (3, 2), (4, 5), (5, 4)]:
        moved = nxt[:, a] != poses  # a blocked move is a self-loop
        assert moved.any()
        assert np.array_equal(nxt[nxt[moved, a], inverse], poses[moved])


# -- bad input ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        ({"scene": "castle"}, ValueError, "unknown scene 'castle'; valid scenes: studio, apartment, house"),
        ({"scene": "studio", "targets": ["spaceship"]}, ValueError, "unknown label 'spaceship'"),
        ({"scene": "studio", "targets": ["toilet"]}, ValueError, "not in scene 'studio'; valid targets"),
        ({"scene": "studio", "resolution": 4}, ValueError, "too small: at least 8"),
        ({"scene": "studio", "resolution": 32.0}, TypeError, "resolution must be an int"),
        ({"scene": "studio", "renderer": "vulkan"}, ValueError, "valid renderers: tiny, egl"),
        ({"scene": "studio", "cache": "ram"}, ValueError, "valid choices: memory, disk, none"),
        ({"scene": "studio", "render_mode": "ansi"}, ValueError, "valid render modes"),
    ],
)
def test_bad_constructor_arguments(kwargs, error, message):
    with pytest.raises(error, match=message):
        gym.make("ObjectSearch-v0", **kwargs)


def test_bad_reset_and_step_leave_the_env_usable(tiny_env):
    obs, info = tiny_env.reset(seed=0, options={"target": "plant"})
    pose = info["pose"]
    with pytest.raises(ValueError, match="unknown label 'sofa_bed'"):
        tiny_env.reset(options={"target": "sofa_bed"})
    with pytest.raises(ValueError, match="not a target of this env; valid targets: television, plant"):
        tiny_env.reset(options={"target": "sofa"})
    with pytest.raises(ValueError, match="not a free pose"):
        tiny_env.reset(options={"target": "plant", "start_pose": (0, 0, 0)})
    with pytest.raises(ValueError, match="start_pose must be"):
        tiny_env.reset(options={"target": "plant", "start_pose": "north"})
    with pytest.raises(ValueError, match="unknown reset options"):
        tiny_env.reset(options={"goal": "plant"})
    for bad in (6, -1, 2.5, "left", np.array([1, 2])):
        with pytest.raises(ValueError, match="valid actions: 0 move_forward"):
            tiny_env.step(bad)
    assert tiny_env.unwrapped.pose == pose  # nothing above moved the robot
    obs2, _, _, _, info2 = tiny_env.step(np.int64(4))
    assert info2["pose"] == (pose[0], pose[1], (pose[2] + 1) % 4)
    assert tiny_env.observation_space.contains(obs2)


def test_unreachable_start_pose_is_refused():
    # a wardrobe cuts a pocket off the west end of the room
    from hiem_envs.scenes.layout import single_room

    spec = single_room(
        (3.0, 1.6),
        [("television", 2.75, 0.8, 2), ("tv_stand", 2.75, 0.8, 2), ("wardrobe", 0.95, 0.8, 0)],
        ["television"],
    )
    env = gym.make("ObjectSearch-v0", scene=spec, resolution=16)
    try:
        assert not env.unwrapped.grid.free[:3].any()
        with pytest.raises(ValueError, match="unreachable: its cell is cut off"):
            env.reset(options={"target": "television", "start_pose": (1, 4, 0)})
        with pytest.raises(ValueError, match="not a free pose"):
            env.reset(options={"target": "television", "start_pose": (99, 4, 0)})
        env.reset(seed=0)
    finally:
        env.close()


# -- caches ------------------------------------------------------------------------------------
def test_disk_cache_is_reused_and_matches_memory(tmp_path):
    kw = {"scene": tiny_spec(), "resolution": 16}
    a = gym.make("ObjectSearch-v0", cache="disk", cache_dir=tmp_path, **kw)
    path = a.unwrapped.cache_path
    assert path.exists()
    mtime = os.stat(path).st_mtime_ns
    b = gym.make("ObjectSearch-v0", cache="disk", cache_dir=tmp_path, **kw)
    m = gym.make("ObjectSearch-v0", cache="memory", **kw)
    n = gym.make("ObjectSearch-v0", cache=False, **kw)
    try:
        assert os.stat(path).st_mtime_ns == mtime  # read, not rewritten
        for env in (a, b, m, n):
            env.reset(seed=5)
        for _ in range(30):
            outs = [env.step(3)[0] for env in (a, b, m, n)]
            for o in outs[1:]:
                for key in ("rgb", "segmentation", "depth"):
                    assert np.array_equal(o[key], outs[0][key])
    finally:
        for env in (a, b, m, n):
            env.close()


def test_disk_cache_key_changes_with_camera(tmp_path):
    a = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16, cache="disk", cache_dir=tmp_path)
    b = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16, fov=75.0, cache="disk", cache_dir=tmp_path)
    assert a.unwrapped.cache_path != b.unwrapped.cache_path
    a.close()
    b.close()


@pytest.mark.parametrize("damage", ["truncate", "flip", "stale"])
def test_corrupt_or_stale_cache_is_rebuilt(tmp_path, damage):
    kw = {"scene": tiny_spec(), "resolution": 16, "cache": "disk", "cache_dir": tmp_path}
    env = gym.make("ObjectSearch-v0", **kw)
    path = env.unwrapped.cache_path
    good = env.unwrapped.table.rgb.copy()
    env.close()
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip":
        data[len(data) // 2] ^= 0xFF  # inside the image arrays: only the checksum notices
    else:
        other = gym.make(
            "ObjectSearch-v0", scene=tiny_spec(), resolution=16, fov=75.0, cache="disk", cache_dir=tmp_path
        )
        data = bytearray(other.unwrapped.cache_path.read_bytes())
        other.close()
    path.write_bytes(bytes(data))
    with pytest.warns(UserWarning, match="rebuilding"):
        env = gym.make("ObjectSearch-v0", **kw)
    try:
        assert np.array_equal(env.unwrapped.table.rgb, good)
    finally:
        env.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the rebuilt file is good again
        gym.make("ObjectSearch-v0", **kw).close()


# -- resources ---------------------------------------------------------------------------------
def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _connected(client: int) -> bool:
    return bool(p.getConnectionInfo(physicsClientId=client)["isConnected"])


def test_make_close_cycles_leak_nothing(tmp_path):
    kw = {"scene": tiny_spec(), "resolution": 16, "cache": "disk", "cache_dir": tmp_path}
    gym.make("ObjectSearch-v0", **kw).close()  # warm the disk cache
    clients = []
    rss = []
    for i in range(500):
        env = gym.make("ObjectSearch-v0", **kw)
        env.reset(seed=i)
        env.step(i % 6)
        clients.append(env.unwrapped.sim.client)
        env.close()
        env.close()  # twice is fine
        if i in (50, 499):
            gc.collect()
            rss.append(_rss_mb())
    assert not any(_connected(c) for c in clients)
    assert rss[1] - rss[0] < 25, f"memory grew by {rss[1] - rss[0]:.1f} MB over 450 make/close cycles"


def test_forgotten_env_releases_its_client():
    env = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16)
    client = env.unwrapped.sim.client
    assert _connected(client)
    del env
    gc.collect()
    assert not _connected(client)


def test_subproc_vec_env_of_two():
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    vec = make_vec_env(
        "ObjectSearch-v0",
        n_envs=2,
        seed=0,
        vec_env_cls=SubprocVecEnv,
        env_kwargs={"scene": tiny_spec(), "resolution": 16},
    )
    try:
        obs = vec.reset()
        assert obs["rgb"].shape == (2, 16, 16, 3) and obs["target"].shape == (2,)
        rng = np.random.default_rng(0)
        successes = np.zeros(2, dtype=int)
        for _ in range(300):
            obs, rewards, dones, infos = vec.step(rng.integers(0, 6, size=2))
            found = np.array([info["is_success"] for info in infos])
            np.testing.assert_array_equal(rewards, found.astype(np.float32))  # reward 1 exactly on success
            assert not (found & ~dones).any()  # and success ends the episode
            successes += found
        assert (successes >= 10).all()  # random search finds things in a 2 m room (33 and 35 times), in each worker
        assert vec.get_attr("success_threshold") == [0.05, 0.05]
    finally:
        vec.close()


def test_top_down_map(studio_env):
    studio_env.reset(seed=0)
    base = studio_env.unwrapped
    img = base.top_down_map(trajectory=[base.pose, base.pose], subgoals=[LABEL_IDS["sofa"]])
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.shape[1] >= int(base.spec_scene.size[0] * 60)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 10  # it drew objects, not a blank page


def test_egl_renderer_sees_the_same_scene():
    kw = {"scene": tiny_spec(), "resolution": 16, "cache": "none"}
    try:
        egl = gym.make("ObjectSearch-v0", renderer="egl", **kw)
    except RuntimeError as e:  # no EGL library or device on this machine
        pytest.skip(str(e))
    tiny = gym.make("ObjectSearch-v0", **kw)
    try:
        agree = []
        for env in (egl, tiny):
            env.reset(seed=0, options={"target": "plant", "start_pose": tiny.unwrapped.pose})
        for action in (4, 4, 1, 4, 0):
            a, b = egl.step(action)[0], tiny.step(action)[0]
            agree.append((a["segmentation"] == b["segmentation"]).mean())
        assert np.mean(agree) > 0.85  # the renderers differ only along edges
    finally:
        egl.close()
        tiny.close()


def test_culling_never_changes_a_picture(studio_env):
    from hiem_envs.sim import BulletScene

    base = studio_env.unwrapped
    plain = BulletScene(base.spec_scene, base.camera, cull=False)
    try:
        assert base._visible.mean() < 0.8  # culling does hide bodies
        for i in range(0, base.grid.n_poses, 3):
            rgb, seg, depth = plain.render(*base._world[i])
            assert np.array_equal(rgb, base.table.rgb[i]) and np.array_equal(seg, base.table.segmentation[i])
            assert np.array_equal(depth, base.table.depth[i])
    finally:
        plain.close()


def _spec_parts(spec: SceneSpec) -> int:
    return sum(len(o.parts) for o in spec.objects)


@functools.cache
def _scene(scene: str | int) -> SceneSpec:
    from hiem_envs.scenes.presets import resolve_scene

    return resolve_scene(scene)


# house 7 lost the wall at y = 6.6 m when bodies held more parts than pybullet keeps per array
@pytest.mark.parametrize("scene", ["studio", "apartment", "house", 0, 7, 21])
def test_every_part_of_a_scene_is_drawn(scene):
    from hiem_envs.sim.bullet import BulletScene, Camera

    spec = _scene(scene)
    sim = BulletScene(spec, Camera(resolution=16))
    try:
        assert sim.n_visual_shapes == _spec_parts(spec)
    finally:
        sim.close()


def test_groups_larger_than_pybullets_array_limit_are_split():
    from hiem_envs.scenes.models import Part
    from hiem_envs.scenes.spec import SceneObject
    from hiem_envs.sim.bullet import BulletScene, Camera, max_shapes_per_array

    limit = max_shapes_per_array()
    n = 3 * limit + 1
    pillars = tuple(Part("box", (0.02, 0.02, 0.5), (0.1 + 0.05 * i, 1.0, 0.5), (0.5, 0.5, 0.5)) for i in range(n))
    spec = SceneSpec("pillars", (8.0, 2.0), (), (SceneObject("wall", pillars),), ())
    sim = BulletScene(spec, Camera(resolution=16))
    try:
        assert sim.n_visual_shapes == n
        assert len(sim._bodies) == 4  # ceil(n / limit)
    finally:
        sim.close()


def test_a_truncated_body_is_an_error_not_a_hole(monkeypatch):
    from hiem_envs.sim import bullet

    # pretend pybullet kept more per array than it does: the build must refuse, not drop parts
    monkeypatch.setattr(bullet, "max_shapes_per_array", lambda: 10_000)
    with pytest.raises(RuntimeError, match="visual shapes of one body"):
        bullet.BulletScene(_scene("house"), bullet.Camera(resolution=16))


def test_walls_hide_what_is_behind_them():
    """House 7, pose (40, 21, 1): a wall 2.3 m ahead, the bed behind it."""
    from hiem_envs.sim.bullet import BulletScene, Camera

    sim = BulletScene(_scene(7), Camera(resolution=32))
    try:
        for cull in (True, False):
            sim.cull = cull
            _, seg, depth = sim.render((40 + 0.5) * 0.2, (21 + 0.5) * 0.2, np.pi / 2)
            assert (seg == LABEL_IDS["bed"]).sum() == 0
            assert seg[16, 16] == LABEL_IDS["wall"]
            assert depth[16, 16] == pytest.approx(2.3, abs=0.1)
    finally:
        sim.close()
