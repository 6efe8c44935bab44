"""Sub-goal helpers: visibility, valid mask, intrinsic reward, downsampling (synthetic images)."""

from __future__ import annotations

import numpy as np
import pytest

from hiem_sb3.common.subgoals import (
    DOOR_FRAME_LABEL_ID,
    default_subgoal_label_ids,
    downsample_depth,
    downsample_segmentation,
    intrinsic_reward,
    label_shares,
    quantize_shares,
    subgoal_lookup,
    subgoal_thresholds,
    valid_subgoal_mask,
)

N_LABELS = 41
SOFA, TV, CHAIR = 5, 6, 16
SUBGOALS = default_subgoal_label_ids(N_LABELS)
LOOKUP = subgoal_lookup(SUBGOALS, N_LABELS)


def synthetic_segmentation() -> np.ndarray:
    seg = np.full((20, 20), 1, dtype=np.uint8)  # wall
    seg[10:] = 2  # floor
    seg[0:10, 0:10] = SOFA  # a quarter of the image
    seg[19, 19] = TV  # one pixel
    return seg


def test_subgoal_space_excludes_walls_floors_ceilings() -> None:
    # the default space: the door frames first, then every object; the authors': the objects only
    assert SUBGOALS[0] == DOOR_FRAME_LABEL_ID and all(label >= 5 for label in SUBGOALS[1:])
    assert len(SUBGOALS) == N_LABELS - 4
    assert LOOKUP[SOFA] == SUBGOALS.index(SOFA) and LOOKUP[1] == -1 and LOOKUP[DOOR_FRAME_LABEL_ID] == 0
    objects = default_subgoal_label_ids(N_LABELS, door_frames=False)
    assert objects == SUBGOALS[1:] and all(label >= 5 for label in objects)


def test_label_shares() -> None:
    shares = label_shares(synthetic_segmentation()[None], N_LABELS)
    assert shares.shape == (1, N_LABELS)
    assert shares[0, SOFA] == pytest.approx(0.25)
    assert shares[0, TV] == pytest.approx(1 / 400)
    assert shares[0, CHAIR] == 0.0
    assert shares.sum() == pytest.approx(1.0)


def test_valid_mask_from_history() -> None:
    frames = np.stack([synthetic_segmentation(), np.full((20, 20), 1, np.uint8)])
    visible = label_shares(frames, N_LABELS) > 0  # frame 0 sees sofa and TV, frame 1 only wall
    mask = valid_subgoal_mask(visible[None], SUBGOALS)  # history of 2 frames, 1 env
    assert mask.shape == (1, len(SUBGOALS) + 1)
    assert mask[0, LOOKUP[SOFA]] and mask[0, LOOKUP[TV]]
    assert not mask[0, LOOKUP[CHAIR]]
    assert mask[0, -1]  # "random" always valid
    assert mask.sum() == 3
    only_wall = valid_subgoal_mask(visible[None, 1:], SUBGOALS)
    assert only_wall.sum() == 1 and only_wall[0, -1]


def test_intrinsic_reward_threshold() -> None:
    shares = label_shares(synthetic_segmentation()[None].repeat(4, axis=0), N_LABELS)
    subgoals = np.array([LOOKUP[SOFA], LOOKUP[TV], LOOKUP[CHAIR], len(SUBGOALS)])  # last: random
    np.testing.assert_array_equal(intrinsic_reward(shares, subgoals, SUBGOALS, 0.25), [1, 0, 0, 0])
    np.testing.assert_array_equal(intrinsic_reward(shares, subgoals, SUBGOALS, 0.26), [0, 0, 0, 0])
    np.testing.assert_array_equal(intrinsic_reward(shares, subgoals, SUBGOALS, 0.001), [1, 1, 0, 0])


def test_intrinsic_reward_per_label_threshold() -> None:
    shares = label_shares(synthetic_segmentation()[None].repeat(4, axis=0), N_LABELS)
    subgoals = np.array([LOOKUP[SOFA], LOOKUP[TV], LOOKUP[CHAIR], len(SUBGOALS)])
    per_label = np.full(N_LABELS, 0.001, dtype=np.float32)
    per_label[SOFA] = 0.9  # the sofa now needs far more of the view; the TV still counts
    np.testing.assert_array_equal(intrinsic_reward(shares, subgoals, SUBGOALS, per_label), [0, 1, 0, 0])
    thresholds = subgoal_thresholds(per_label, subgoals, SUBGOALS)
    np.testing.assert_allclose(thresholds[:3], [0.9, 0.001, 0.001])
    assert thresholds[3] == np.inf  # "random" is never reached


def test_downsample_segmentation_area_pooling() -> None:
    maps = downsample_segmentation(synthetic_segmentation()[None], N_LABELS, resolution=10)
    assert maps.shape == (1, N_LABELS, 10, 10)
    np.testing.assert_allclose(maps.sum(axis=1), 1.0, atol=1e-6)  # shares of each cell
    np.testing.assert_allclose(maps[0, SOFA, :5, :5], 1.0)
    assert maps[0, SOFA, 5:].sum() == 0 and maps[0, SOFA, :, 5:].sum() == 0
    assert maps[0, TV, 9, 9] == pytest.approx(0.25)  # one pixel of a 2x2 cell
    # a size that does not divide: still a partition of the image
    odd = np.random.default_rng(0).integers(0, N_LABELS, size=(2, 23, 17)).astype(np.uint8)
    pooled = downsample_segmentation(odd, N_LABELS, resolution=10)
    np.testing.assert_allclose(pooled.sum(axis=1), 1.0, atol=1e-5)
    # a label is visible in the image iff it is non-zero somewhere in its map
    np.testing.assert_array_equal(pooled.reshape(2, N_LABELS, -1).max(-1) > 0, label_shares(odd, N_LABELS) > 0)
    with pytest.raises(ValueError, match="smaller than the policy resolution"):
        downsample_segmentation(np.zeros((1, 8, 8), np.uint8), N_LABELS, resolution=10)


def test_quantize_keeps_visibility() -> None:
    shares = np.array([0.0, 1e-4, 0.5, 1.0])
    q = quantize_shares(shares)
    np.testing.assert_array_equal(q > 0, shares > 0)
    assert q[-1] == 255


def test_downsample_depth_mean() -> None:
    depth = np.zeros((1, 20, 20), np.float32)
    depth[0, :10] = 4.0
    small = downsample_depth(depth, resolution=10)
    np.testing.assert_allclose(small[0, :5], 4.0)
    np.testing.assert_allclose(small[0, 5:], 0.0)


def test_make_frame_and_push_frame() -> None:
    from gymnasium import spaces

    from hiem_sb3.common.frames import DEFAULT_MAX_DEPTH, make_frame, max_depth_of, push_frame

    n_labels, r = 7, 2
    seg = np.zeros((1, 4, 4), dtype=np.int64)
    seg[0, :2, :2] = 6  # label 6 fills the top-left output cell
    depth = np.full((1, 4, 4), 5.0, dtype=np.float32)
    frame, shares = make_frame({"segmentation": seg, "depth": depth, "target": np.array([6])}, n_labels, r, 10.0)
    assert frame.seg.shape == (1, r, r, n_labels) and frame.seg.dtype == np.uint8
    assert frame.seg[0, 0, 0, 6] == 255 and frame.seg[0, 1, 1, 6] == 0 and frame.seg[0, 1, 1, 0] == 255
    assert np.all(frame.depth == 128)  # 5 m of 10 m
    assert frame.target.tolist() == [6]
    np.testing.assert_allclose(shares[0, [0, 6]], [0.75, 0.25])

    box = spaces.Box(0.0, 4.0, (4, 4))
    assert max_depth_of(spaces.Dict({"depth": box})) == 4.0
    assert max_depth_of(spaces.Dict({"depth": spaces.Box(0.0, np.inf, (4, 4))})) == DEFAULT_MAX_DEPTH

    t = 3
    state = (
        np.array([2, 3]),
        np.array([4, 5]),
        np.array([6, 7]),
        np.zeros((2, t, r, r, n_labels), dtype=np.uint8),
        np.zeros((2, t, r, r), dtype=np.uint8),
        np.zeros((2, t, n_labels), dtype=bool),
    )
    two = type(frame)(np.repeat(frame.seg, 2, 0), np.repeat(frame.depth, 2, 0), np.repeat(frame.target, 2))
    visible = np.repeat(shares > 0, 2, 0)
    out = push_frame(state, two, visible, np.array([True, False]))
    assert out[0].tolist() == [-1, 3] and out[1].tolist() == [0, 5] and out[2].tolist() == [0, 7]
    assert np.all(out[3][0] == frame.seg[0])  # episode start: the whole history is the frame
    assert np.all(out[3][1, :-1] == 0) and np.all(out[3][1, -1] == frame.seg[0])  # rolled by one
    assert out[5][1, -1, 6] and not out[5][1, 0, 6]
    assert state[0].tolist() == [2, 3] and not state[3].any()  # inputs untouched
