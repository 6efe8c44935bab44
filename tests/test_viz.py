"""Pictures and videos: the map's markers, legend, labels and palette; episode videos written and read back."""

from __future__ import annotations

import dataclasses

import cv2
import gymnasium as gym
import numpy as np
import pytest

import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)
from hiem_envs.scenes.catalogue import LABEL_IDS, OBJECT_LABELS
from hiem_envs.video import gif_palette, quantize, save_video, write_gif
from hiem_envs.viz import (
    END_COLOR,
    FREE_COLOR,
    GOAL_COLOR,
    RANDOM_COLOR,
    START_COLOR,
    WHITE,
    env_picture,
    episode_title,
    label_colors,
    render_map,
)
from hiem_sb3 import Episode, OraclePolicy, RandomPolicy
from hiem_sb3.video import main as video_main
from hiem_sb3.video import record_episode

SOFA, ARMCHAIR, BOOKSHELF, PLANT = (LABEL_IDS[n] for n in ("sofa", "armchair", "bookshelf", "plant"))
# On the studio's row 15 (cells 3..16 free), heading +x: "random" 3 -> 5, sofa 5 -> 7, plant only while
# turning at 7, bookshelf 7 -> 9, then armchair back 9 -> 7 over the bookshelf's whole stretch.
PATH = [(x, 15, 0) for x in range(3, 8)] + [(7, 15, 1), (7, 15, 0), (8, 15, 0), (9, 15, 0), (8, 15, 0), (7, 15, 0)]
SUBGOALS = [-1, -1, SOFA, SOFA, PLANT, PLANT, BOOKSHELF, BOOKSHELF, ARMCHAIR, ARMCHAIR]


@pytest.fixture(scope="module")
def apartment():
    env = gym.make("ObjectSearch-v0", resolution=16)
    yield env
    env.close()


def _lab(colors: np.ndarray) -> np.ndarray:
    rgb = np.asarray(colors, dtype=np.float32).reshape(-1, 1, 3) / 255
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab).reshape(-1, 3)


def _studio_picture(env: gym.Env, **kwargs) -> object:
    base = env.unwrapped
    return render_map(base.spec_scene, base.grid, trajectory=PATH, subgoals=SUBGOALS, scale=60, **kwargs)


def test_object_colours_are_distinguishable():
    colors = label_colors()
    objects = _lab(colors[[LABEL_IDS[n] for n in OBJECT_LABELS]])
    dist = np.linalg.norm(objects[:, None] - objects[None], axis=2)
    np.fill_diagonal(dist, np.inf)
    assert dist.min() >= 15  # CIE76; the hue wheel before had two greens 3 apart
    # and none is mistaken for the map's own colours (floor, free and goal cells, markers, the random path)
    own = _lab([WHITE, FREE_COLOR, GOAL_COLOR, START_COLOR, END_COLOR, RANDOM_COLOR, colors[1], colors[4]])
    assert np.linalg.norm(objects[:, None] - own[None], axis=2).min() >= 15


def test_legend_lists_exactly_the_subgoals_drawn(studio_env):
    picture = _studio_picture(studio_env)
    subgoals = [e.label for e in picture.legend if e.kind == "subgoal"]
    # the plant drew no line (turns only) and the armchair's stretch covers the bookshelf's
    assert subgoals == [-1, SOFA, ARMCHAIR]
    assert [e.kind for e in picture.legend[:2]] == ["start", "end"]
    objects = {e.text for e in picture.legend if e.kind == "object"}
    assert objects == set(studio_env.unwrapped.spec_scene.labels_present())
    # one sub-goal per pose, as rollout gives them (the last one ignored), draws the same legend
    base = studio_env.unwrapped
    padded = render_map(base.spec_scene, base.grid, trajectory=PATH, subgoals=[*SUBGOALS, BOOKSHELF], scale=60)
    assert padded.legend == picture.legend


def test_path_colours_and_markers_at_their_cells(studio_env):
    picture = _studio_picture(studio_env)
    img = picture.image

    def at(pose, dx=0, dy=0):
        x, y = picture.pixel(pose)
        return tuple(int(c) for c in img[y + dy, x + dx])

    colors = label_colors()
    start, end = PATH[0], PATH[-1]
    # a few pixels left of and above a cell's centre lie off the (horizontal) path, inside the marker
    assert at(start, -2, -4) == START_COLOR
    assert at(end, -4, -5) == END_COLOR
    assert at((9, 15), -4, -5) == FREE_COLOR  # no marker where the path turned back
    # each stretch in its sub-goal's map colour, at the centres of the cells it crosses
    assert at((4, 15)) == RANDOM_COLOR
    assert at((6, 15)) == tuple(int(c) for c in colors[SOFA])
    assert at((8, 15), 6) == tuple(int(c) for c in colors[ARMCHAIR])  # beyond the end marker's tip
    # without a trajectory the robot is marked, and the legend says so
    base = studio_env.unwrapped
    alone = render_map(base.spec_scene, base.grid, robot=(5, 15, 0), scale=60)
    x, y = alone.pixel((5, 15))
    assert tuple(int(c) for c in alone.image[y, x]) == END_COLOR
    assert [e.kind for e in alone.legend][:1] == ["robot"]
    assert not any(e.kind in ("start", "end", "subgoal") for e in alone.legend)


def test_legend_is_no_taller_than_the_map(apartment):
    base = apartment.unwrapped
    # a walk over the whole flat with another sub-goal at every move: 30 rows of objects and 30 of sub-goals
    cells = base.grid.cells
    path = [(int(x), int(y), 0) for x, y in cells[:: max(1, len(cells) // 60)]]
    subgoals = [LABEL_IDS[OBJECT_LABELS[i % 30]] for i in range(len(path) - 1)]
    for scale in (20, 40, 60):
        picture = render_map(base.spec_scene, base.grid, trajectory=path, subgoals=subgoals, scale=scale)
        _, map_y, map_w, map_h = picture.map_box
        lx, ly, lw, lh = picture.legend_box
        assert lh <= map_h and ly == map_y and lx == map_w
        assert picture.image.shape[1] == map_w + lw
        # the legend's box holds drawn pixels, and nothing is drawn below it
        assert (picture.image[ly : ly + lh, lx:] != 255).any()
        assert (picture.image[ly + lh :, lx:] == 255).all()


def test_room_names_cover_nothing(apartment):
    base = apartment.unwrapped
    spec = base.spec_scene
    path = [(38, 11, 2), (37, 11, 2), (36, 11, 2), (35, 11, 2)]
    kwargs = {"trajectory": path, "subgoals": None, "goal_cells": base.grid.cells[:200], "scale": 60}
    named = render_map(spec, base.grid, **kwargs).image
    unnamed = render_map(dataclasses.replace(spec, rooms=[]), base.grid, **kwargs).image
    text = np.any(named != unnamed, axis=2)
    assert text.sum() > 100  # four names were written
    under = unnamed[text]
    floor = np.all(under == WHITE, axis=1) | np.all(under == FREE_COLOR, axis=1)
    assert floor.all()  # only on bare floor: no furniture, wall, goal cell, path or marker


def test_title_names_scene_target_steps_shortest_and_outcome(studio_env):
    base = studio_env.unwrapped
    studio_env.reset(seed=0, options={"target": "television"})
    path, done = [base.pose], False
    shortest = int(base.distances[base.target][base.grid.index_of(*base.pose)])
    while not done:  # the shortest path
        _, _, done, _, info = studio_env.step(base.optimal_actions()[0])
        path.append(info["pose"])
    picture = env_picture(studio_env, path, agent="Oracle")
    title = " | ".join(picture.title_lines)  # wrapped at the separators, to the studio's narrow picture
    assert title == f"Oracle | studio: find television | {len(path) - 1} steps, shortest {shortest} | success"
    for line in picture.title_lines:
        assert cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)[0][0] < picture.image.shape[1]
    failed = " | ".join(env_picture(studio_env, path[:-1]).title_lines)
    assert failed.endswith("| failure") and failed.startswith("studio: find television")
    # the map's image is the env's top_down_map, old calls included
    img = base.top_down_map(trajectory=path)
    assert np.array_equal(img, env_picture(studio_env, path).image)
    assert base.top_down_map().ndim == 3
    narrow = episode_title("studio", "television", 12, 3, True, agent="a long agent name")
    assert narrow.count(" | ") == 3


def test_bad_subgoals_are_refused(studio_env):
    base = studio_env.unwrapped
    with pytest.raises(ValueError, match="one per step"):
        render_map(base.spec_scene, base.grid, trajectory=PATH, subgoals=SUBGOALS[:3])
    with pytest.raises(ValueError, match="-1 \\(random\\)"):
        render_map(base.spec_scene, base.grid, trajectory=PATH, subgoals=[99] * len(SUBGOALS))


def _count_frames(path) -> int:
    capture = cv2.VideoCapture(str(path))
    n = 0
    while capture.read()[0]:
        n += 1
    capture.release()
    return n


def test_oracle_video_has_one_frame_per_pose(studio_env, tmp_path):
    start = (16, 3, 2)
    oracle = OraclePolicy(studio_env, seed=0)
    result = record_episode(oracle, studio_env, Episode("television", start), tmp_path / "o.mp4", hold_s=0)
    assert result["success"] and result["frames"] == result["steps"] + 1
    assert _count_frames(tmp_path / "o.mp4") == result["steps"] + 1
    held = record_episode(oracle, studio_env, Episode("television", start), tmp_path / "h.mp4", fps=4, hold_s=0.5)
    assert _count_frames(tmp_path / "h.mp4") == held["frames"] == held["steps"] + 1 + 2


def test_random_video_as_gif(studio_env, tmp_path):
    policy = RandomPolicy(studio_env, seed=3)
    result = record_episode(policy, studio_env, Episode("television", (16, 3, 2)), tmp_path / "r.gif", scale=30)
    ok, animation = cv2.imreadanimation(str(tmp_path / "r.gif"))
    assert ok and len(animation.frames) == result["frames"] == result["steps"] + 1
    assert animation.durations[0] == 250 and animation.durations[-1] == 1250  # 4 fps, the last held 1 s


def test_gif_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    flat = np.full((30, 41, 3), 255, dtype=np.uint8)
    flat[5:20, 3:30] = (10, 200, 30)
    moved = flat.copy()
    moved[22:28, 10:12] = (0, 0, 255)
    noise = rng.integers(0, 256, (30, 41, 3), dtype=np.uint8)  # > 255 colours: LZW table resets, k-means
    frames = [flat, moved, moved.copy(), noise]
    write_gif(tmp_path / "t.gif", frames, fps=10, hold_s=0)
    ok, animation = cv2.imreadanimation(str(tmp_path / "t.gif"))
    assert ok and len(animation.frames) == 4
    decoded = [f[..., :3][..., ::-1] for f in animation.frames]
    assert np.array_equal(decoded[0], flat) and np.array_equal(decoded[1], moved)
    assert np.array_equal(decoded[2], moved)
    palette = gif_palette(frames)
    assert np.array_equal(decoded[3], palette[quantize(noise, palette)])


def test_bad_video_path_refused_before_playing(studio_env, tmp_path):
    class Untouchable:
        def predict(self, *args, **kwargs):
            raise AssertionError("the episode was played")

    with pytest.raises(ValueError, match=r"\.mp4, \.gif"):
        record_episode(Untouchable(), studio_env, Episode("television", (16, 3, 2)), tmp_path / "x.avi")
    with pytest.raises(ValueError, match="no frames"):
        save_video(tmp_path / "e.mp4", [])


def test_hiem_video_command(tmp_path, capsys):
    out, picture = tmp_path / "oracle.mp4", tmp_path / "oracle.png"
    video_main(["--agent", "oracle", "--env-kwargs", "scene:studio", "--out", str(out), "--picture", str(picture)])
    assert "Oracle (privileged)" in capsys.readouterr().out
    assert _count_frames(out) > 1 and cv2.imread(str(picture)) is not None
    with pytest.raises(SystemExit):
        video_main(["--agent", "nobody", "--out", str(out)])
    assert "valid are" in capsys.readouterr().err


@pytest.mark.slow
def test_shipped_agent_video(tmp_path):
    from hiem_sb3 import load_pretrained, make_episodes, pretrained_info
    from hiem_sb3.common.evaluation import exploration

    env = gym.make("ObjectSearch-v0", **pretrained_info("hiem-apartment")["env_kwargs"])
    try:
        model = load_pretrained("hiem-apartment", env=env, device="cpu")
        model.set_random_seed(0)
        episode = make_episodes(env, 85, 2021)[84]
        with exploration(model, 0.1):
            result = record_episode(model, env, episode, tmp_path / "hiem.mp4", agent="hiem", scale=20, hold_s=0)
    finally:
        env.close()
    assert len(result["subgoals"]) == result["steps"] + 1
    assert _count_frames(tmp_path / "hiem.mp4") == result["frames"] == result["steps"] + 1
