"""Learned perception: data generator, training, checkpoints and the PredictedPerception wrapper."""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torch.nn import functional as F

import hiem_envs
from hiem_envs.envs.object_search import ObjectSearchEnv
from hiem_envs.perception import (
    DEFAULT_CHECKPOINT,
    CheckpointError,
    DatasetConfig,
    PerceptionConfig,
    PerceptionMetrics,
    PerceptionNet,
    PredictedPerception,
    PredictedPerceptionVector,
    generate_dataset,
    load_checkpoint,
    load_split,
    predict_batch,
    save_checkpoint,
)
from hiem_envs.perception.train import TrainConfig, evaluate, fit, main, perception_loss
from hiem_envs.perception.wrapper import MAX_SCALE, check_resolution, servable_resolutions, upsample_by_label
from tests.conftest import tiny_spec

RES = 16


def _tiny_config(width: int = 8) -> PerceptionConfig:
    return PerceptionConfig(resolution=RES, n_labels=hiem_envs.N_LABELS, max_depth=10.0, width=width)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    spec = tiny_spec()
    out = tmp_path_factory.mktemp("pdata")
    cfg = DatasetConfig(seed=3, resolution=RES, poses_per_scene=64)
    generate_dataset(out, cfg, scenes={"train": [spec, spec], "val": [spec], "test": [spec]}, progress=False)
    return out


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "model.pt", PerceptionNet(_tiny_config()).eval())


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_dataset_is_deterministic_and_split_by_scene(tmp_path: Path, tiny_data: Path) -> None:
    spec = tiny_spec()
    cfg = DatasetConfig(seed=3, resolution=RES, poses_per_scene=64)
    generate_dataset(tmp_path, cfg, scenes={"train": [spec, spec], "val": [spec], "test": [spec]}, progress=False)
    for split in ("train", "val", "test"):
        assert _digest(tmp_path / f"{split}.npz") == _digest(tiny_data / f"{split}.npz")
    train = load_split(tiny_data / "train.npz")
    assert train.rgb.dtype == np.uint8 and train.segmentation.dtype == np.uint8 and train.depth.dtype == np.float16
    assert train.rgb.shape[1:] == (RES, RES, 3) and len(train) == 128
    # another seed draws other poses
    other = tmp_path / "other"
    cfg2 = DatasetConfig(seed=4, resolution=RES, poses_per_scene=64)
    generate_dataset(other, cfg2, scenes={"train": [spec], "val": [spec], "test": [spec]}, progress=False)
    assert _digest(other / "val.npz") != _digest(tiny_data / "val.npz")
    # drawn scene seeds: reproducible, disjoint across splits
    seeds = DatasetConfig(seed=7).split_seeds()
    assert seeds == DatasetConfig(seed=7).split_seeds() != DatasetConfig(seed=8).split_seeds()
    assert len({s for v in seeds.values() for s in v}) == sum(len(v) for v in seeds.values())


def test_generated_scene_renders_into_a_split(tmp_path: Path) -> None:
    cfg = DatasetConfig(seed=0, resolution=8, poses_per_scene=5, scene_seeds={"train": [11], "val": [12], "test": [13]})
    generate_dataset(tmp_path, cfg, progress=False)
    test = load_split(tmp_path / "test.npz")
    assert len(test) == 5 and set(test.scene.tolist()) == {13}
    assert float(test.depth.max()) <= 10.0 and int(test.segmentation.max()) < hiem_envs.N_LABELS


def test_short_training_lowers_the_loss(tmp_path: Path, tiny_data: Path) -> None:
    torch.manual_seed(0)
    train, val = load_split(tiny_data / "train.npz"), load_split(tiny_data / "val.npz")
    model = PerceptionNet(_tiny_config())
    idx = np.arange(64)
    batch = (
        torch.from_numpy(train.rgb[idx]).permute(0, 3, 1, 2).float() / 255,
        torch.from_numpy(train.segmentation[idx]).long(),
        torch.from_numpy(train.depth[idx].astype(np.float32)),
    )
    model.train()  # batch statistics: the loss of the weights, not of half-warmed running statistics
    with torch.no_grad():
        before = float(perception_loss(model, *batch, None, 1.0)[0])
    cfg = TrainConfig(epochs=2, batch_size=32, lr=5e-3, seed=0)
    history = fit(model, train, val, cfg, tmp_path, progress=False)
    model.train()
    with torch.no_grad():
        after = float(perception_loss(model, *batch, None, 1.0)[0])
    assert after < 0.9 * before
    assert history[-1]["loss"] < history[0]["loss"]
    assert {"miou", "pixel_accuracy", "abs_rel", "rmse"} <= set(history[-1]["val"])
    # checkpoints every epoch, and --resume continues from the last one
    _, state = load_checkpoint(tmp_path / "last.pt")
    assert state["epoch"] == 2 and state["optimizer"] is not None
    more = fit(PerceptionNet(_tiny_config()), train, val, TrainConfig(epochs=3, batch_size=32), tmp_path, resume=True)
    assert [h["epoch"] for h in more] == [1, 2, 3]
    assert load_checkpoint(tmp_path / "last.pt")[1]["epoch"] == 3


def test_train_command_resumes(tmp_path: Path, tiny_data: Path) -> None:
    args = ["--data", str(tiny_data), "--out", str(tmp_path), "--resolution", str(RES), "--width", "4"]
    args += ["--epochs", "1", "--max-steps-per-epoch", "2", "--no-progress"]
    assert main(args) == 0
    assert main([*args[:-5], "--epochs", "2", "--max-steps-per-epoch", "2", "--no-progress", "--resume"]) == 0
    assert load_checkpoint(tmp_path / "last.pt")[1]["epoch"] == 2
    assert (tmp_path / "test_metrics.json").exists()


def test_save_load_gives_identical_predictions(tmp_path: Path, tiny_data: Path) -> None:
    torch.manual_seed(1)
    model = PerceptionNet(_tiny_config())
    fit(model, load_split(tiny_data / "train.npz"), None, TrainConfig(epochs=1, batch_size=32), progress=False)
    model.eval()
    path = save_checkpoint(tmp_path / "m.pt", model)
    loaded, _ = load_checkpoint(path, resolution=RES, n_labels=hiem_envs.N_LABELS, max_depth=10.0)
    rgb = load_split(tiny_data / "val.npz").rgb
    seg_a, depth_a = model.predict(rgb)
    seg_b, depth_b = loaded.predict(rgb)
    np.testing.assert_array_equal(seg_a, seg_b)
    np.testing.assert_array_equal(depth_a, depth_b)
    # the fused inference copy agrees up to float rounding
    seg_c, depth_c = predict_batch(loaded.for_inference(), rgb, batch_size=7)
    assert (seg_c == seg_a).mean() > 0.999
    np.testing.assert_allclose(depth_c, depth_a, rtol=1e-4)


def test_metrics_of_perfect_and_wrong_predictions() -> None:
    seg = np.array([[0, 1], [2, 2]], dtype=np.uint8)
    depth = np.array([[1.0, 2.0], [4.0, 8.0]], dtype=np.float32)
    m = PerceptionMetrics(5)
    m.update(seg, seg, depth, depth)
    r = m.compute()
    assert r["miou"] == 1.0 and r["pixel_accuracy"] == 1.0 and r["abs_rel"] == 0.0 and r["rmse"] == 0.0
    m = PerceptionMetrics(5)
    m.update(np.zeros_like(seg), seg, 2 * depth, depth)
    r = m.compute()
    assert r["miou"] == pytest.approx(0.25 / 3) and r["abs_rel"] == pytest.approx(1.0)
    assert set(r["iou_per_label"]) == {0, 1, 2}


def test_wrapper_keeps_the_space_and_passes_check_env(tiny_ckpt: Path) -> None:
    env = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=RES)
    wrapped = PredictedPerception(env, tiny_ckpt)
    assert wrapped.observation_space == env.observation_space
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(wrapped, skip_render_check=True)
    obs, _ = wrapped.reset(seed=0)
    assert wrapped.observation_space.contains(obs)
    seg, depth = wrapped.unwrapped.table.segmentation, wrapped.unwrapped.table.depth  # ground truth stays there
    assert seg is not None and depth is not None
    model, _ = load_checkpoint(tiny_ckpt)
    want_seg, want_depth = model.predict(obs["rgb"][None])
    assert (obs["segmentation"] == want_seg[0]).mean() > 0.999
    np.testing.assert_allclose(obs["depth"], want_depth[0], rtol=1e-4)
    for _ in range(5):
        obs, *_ = wrapped.step(wrapped.action_space.sample())
        assert wrapped.observation_space.contains(obs)
    wrapped.close()


def test_vector_wrappers_predict_batched(tiny_ckpt: Path) -> None:
    venv = gym.vector.SyncVectorEnv([lambda: ObjectSearchEnv(scene=tiny_spec(), resolution=RES)] * 2)
    wrapped = PredictedPerceptionVector(venv, tiny_ckpt)
    obs, _ = wrapped.reset(seed=0)
    assert obs["segmentation"].shape == (2, RES, RES) and obs["depth"].dtype == np.float32
    assert wrapped.single_observation_space.contains({k: v[0] for k, v in obs.items()})
    wrapped.close()

    from stable_baselines3.common.vec_env import DummyVecEnv

    from hiem_envs.perception.sb3 import VecPredictedPerception

    dummy = DummyVecEnv([lambda: ObjectSearchEnv(scene=tiny_spec(), resolution=RES)] * 2)
    sb3 = VecPredictedPerception(dummy, tiny_ckpt)
    obs3 = sb3.reset()
    assert isinstance(obs3, dict) and obs3["segmentation"].shape == (2, RES, RES)
    sb3.step(np.array([0, 1]))
    sb3.close()


def test_missing_and_mismatched_checkpoints_are_clear(tmp_path: Path, tiny_ckpt: Path) -> None:
    env = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=RES)
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        PredictedPerception(env, tmp_path / "nope.pt")
    big = save_checkpoint(tmp_path / "big.pt", PerceptionNet(PerceptionConfig(resolution=32, width=4)))
    with pytest.raises(CheckpointError, match=r"big.pt' is 32 px and serves resolutions 32 to 64, got 16"):
        PredictedPerception(env, big)
    labels = save_checkpoint(tmp_path / "labels.pt", PerceptionNet(PerceptionConfig(resolution=RES, n_labels=7)))
    with pytest.raises(CheckpointError, match=r"n_labels 7 \(expected 41\)"):
        PredictedPerception(env, labels)
    with pytest.raises(CheckpointError, match="max_depth"):
        PredictedPerception(env, PerceptionNet(PerceptionConfig(resolution=RES, max_depth=5.0)))
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="corrupt"):
        PredictedPerception(env, corrupt)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(tiny_ckpt.read_bytes()[:2000])
    with pytest.raises(CheckpointError, match="corrupt"):
        PredictedPerception(env, truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(CheckpointError, match="not a perception checkpoint"):
        PredictedPerception(env, foreign)
    with pytest.raises(CheckpointError, match="architecture"):
        state = torch.load(tiny_ckpt, weights_only=True)
        state["config"]["architecture"] = "something-else"
        torch.save(state, tmp_path / "arch.pt")
        PredictedPerception(env, tmp_path / "arch.pt")
    env.close()


def test_evaluate_restores_the_training_mode(tiny_data: Path) -> None:
    model = PerceptionNet(_tiny_config(width=4)).train()
    split = load_split(tiny_data / "val.npz")
    metrics = evaluate(model, split)
    assert model.training
    # scored in eval mode (batch norm on its running statistics, left as they were), whatever the mode it came in
    assert metrics == evaluate(model.eval(), split)
    seg, depth = predict_batch(model, split.rgb)  # the eval-mode predictions, scored here by hand
    rmse = np.sqrt(np.mean((depth.astype(np.float64) - np.maximum(split.depth, 1e-3)) ** 2))
    assert metrics["rmse"] == pytest.approx(rmse)
    assert metrics["pixel_accuracy"] == pytest.approx(np.mean(seg == split.segmentation))
    model.train()
    with pytest.raises(RuntimeError, match="eval mode"):
        model.predict(np.zeros((1, RES, RES, 3), dtype=np.uint8))


@pytest.mark.skipif(not DEFAULT_CHECKPOINT.exists(), reason="no packaged checkpoint")
def test_packaged_checkpoint_matches_the_default_env() -> None:
    model, state = load_checkpoint(None, resolution=32, n_labels=hiem_envs.N_LABELS, max_depth=10.0)
    assert model.config.resolution == 32 and "test" in state["metrics"]
    assert DEFAULT_CHECKPOINT.stat().st_size < 5_000_000


def test_resolutions_the_model_cannot_serve_are_refused_before_any_work(tiny_ckpt: Path) -> None:
    assert servable_resolutions(RES) == range(RES, MAX_SCALE * RES + 1)
    check_resolution(RES, RES)
    check_resolution(RES, MAX_SCALE * RES)
    for side in (RES - 8, MAX_SCALE * RES + 8):
        env = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=side)
        with pytest.raises(CheckpointError, match=f"is {RES} px and serves resolutions {RES} to {MAX_SCALE * RES}"):
            PredictedPerception(env, tiny_ckpt)
        env.close()
        venv = gym.vector.SyncVectorEnv([lambda side=side: ObjectSearchEnv(scene=tiny_spec(), resolution=side)])
        with pytest.raises(CheckpointError, match=f"got {side}; train one at {side} px"):
            PredictedPerceptionVector(venv, tiny_ckpt)
        venv.close()
    model = load_checkpoint(tiny_ckpt)[0]
    with pytest.raises(CheckpointError, match="serves resolutions"):
        predict_batch(model, np.zeros((1, RES - 8, RES - 8, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match=r"\(N, H, H, 3\)"):
        predict_batch(model, np.zeros((1, RES, RES + 8, 3), dtype=np.uint8))


def test_upsample_by_label_is_bilinear_within_a_region_and_keeps_edges() -> None:
    values = torch.rand(2, 8, 8, generator=torch.Generator().manual_seed(0))
    same = torch.zeros(2, 8, 8, dtype=torch.long)
    want = F.interpolate(values[:, None], size=(13, 13), mode="bilinear", align_corners=False)[:, 0]
    torch.testing.assert_close(upsample_by_label(values, same, torch.zeros(2, 13, 13, dtype=torch.long)), want)
    # an object (label 1, value 1) on the left half of a wall (label 0, value 5): no blending across the edge
    values = torch.full((1, 8, 8), 5.0)
    values[:, :, :4] = 1.0
    labels = (values == 1.0).long()
    out_labels = torch.zeros(1, 12, 12, dtype=torch.long)
    out_labels[:, :, :6] = 1
    out = upsample_by_label(values, labels, out_labels)
    torch.testing.assert_close(out, torch.where(out_labels == 1, 1.0, 5.0))
    plain = F.interpolate(values[:, None], size=(12, 12), mode="bilinear", align_corners=False)[0, 0]
    assert plain[0, 5] > 1.0  # where plain bilinear blends


def test_resized_route_serves_larger_images_consistently(tiny_ckpt: Path) -> None:
    side = RES + 8
    env = ObjectSearchEnv(scene=tiny_spec(), resolution=side)
    wrapped = PredictedPerception(env, tiny_ckpt)
    assert wrapped.observation_space == env.observation_space
    obs, _ = wrapped.reset(seed=0)
    assert obs["segmentation"].shape == (side, side) and wrapped.observation_space.contains(obs)
    rgb = env.table.rgb
    assert rgb is not None
    model = wrapped.model
    seg, depth = predict_batch(model, rgb[:20], batch_size=7)
    # the memoised single-image path (as hiem-reproduce's VecPredictedPerception calls it) gives the same
    for i in (0, 5, 19, 5):
        one_seg, one_depth = wrapped.predict(rgb[i])
        np.testing.assert_array_equal(one_seg, seg[i])
        np.testing.assert_allclose(one_depth, depth[i], rtol=1e-5)
    venv = PredictedPerceptionVector(
        gym.vector.SyncVectorEnv([lambda: ObjectSearchEnv(scene=tiny_spec(), resolution=side)]), tiny_ckpt
    )
    vobs, _ = venv.reset(seed=0)
    np.testing.assert_array_equal(vobs["segmentation"][0], obs["segmentation"])
    venv.close()
    # averaged with its mirror image, the prediction of a mirrored image is the mirrored prediction
    flip_seg, flip_depth = predict_batch(model, rgb[:20, :, ::-1])
    assert (flip_seg[:, :, ::-1] == seg).mean() > 0.999
    np.testing.assert_allclose(flip_depth[:, :, ::-1], depth, rtol=1e-4)
    plain_seg, plain_depth = predict_batch(model, rgb[:20], mirror=False)
    assert not np.allclose(plain_depth, depth)
    wrapped.close()


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_CHECKPOINT.exists(), reason="no packaged checkpoint")
def test_packaged_model_on_the_default_env(one_thread: None) -> None:
    env = gym.make("ObjectSearch-v0")
    wrapped = PredictedPerception(env)
    assert wrapped.observation_space == env.observation_space
    assert wrapped.observation_space["rgb"].shape == (40, 40, 3)
    obs, _ = wrapped.reset(seed=0)
    assert wrapped.observation_space.contains(obs)
    for action in (0, 4, 4, 1, 5):
        obs, *_ = wrapped.step(action)
        assert wrapped.observation_space.contains(obs)
    # close to the ground truth (test scenes: pixel accuracy 0.988, AbsRel 0.096)
    table = env.unwrapped.table
    assert table.rgb is not None and table.segmentation is not None and table.depth is not None
    idx = np.random.default_rng(0).choice(len(table.rgb), size=64, replace=False)
    seg, depth = zip(*(wrapped.predict(table.rgb[i]) for i in idx), strict=True)
    assert (np.stack(seg) == table.segmentation[idx]).mean() > 0.9
    assert np.median(np.abs(np.stack(depth) - table.depth[idx]) / table.depth[idx]) < 0.1
    wrapped.close()
