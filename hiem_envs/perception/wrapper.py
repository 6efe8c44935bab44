"""``PredictedPerception``: segmentation and depth observations predicted from RGB by the network.

A model serves images of its own side as they are, and images up to :data:`MAX_SCALE` times larger
by resizing: the RGB is brought to the model's side (bilinear), the image and its mirror image are
predicted and averaged (log-probabilities and log-depth), and both maps are brought back to the
image's side: label log-probabilities bilinearly, then argmax; log-depth bilinearly among the
neighbours that carry the pixel's label (:func:`upsample_by_label`). That is the most accurate of
the resizings measured on the test scenes (``python benchmarks/perception_accuracy.py --resolution 40``).
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch.nn import functional as F

from hiem_envs.perception.checkpoint import DEFAULT_CHECKPOINT, CheckpointError, check_config, load_checkpoint
from hiem_envs.perception.model import PerceptionNet

#: the largest ratio of an image's side to the model's that the wrappers serve by resizing
MAX_SCALE = 2
#: frames per forward pass when resizing (label log-probabilities at the image's side are large)
_RESIZED_BATCH = 128


def servable_resolutions(model_resolution: int) -> range:
    """Image sides a model of ``model_resolution`` px serves: its own, and larger ones up to :data:`MAX_SCALE` times.

    Smaller images are refused: their scores were not measured to meet the bars.

    :param model_resolution: the model's image side
    """
    return range(model_resolution, MAX_SCALE * model_resolution + 1)


def check_resolution(model_resolution: int, resolution: int, source: str = "the perception model") -> None:
    """Raise :class:`CheckpointError` when a model cannot serve images of side ``resolution``.

    :param model_resolution: the model's image side
    :param resolution: the images' side
    :param source: what the model came from, for the message
    """
    valid = servable_resolutions(model_resolution)
    if resolution not in valid:
        raise CheckpointError(
            f"{source} is {model_resolution} px and serves resolutions {valid.start} to {valid.stop - 1}, "
            f"got {resolution}; train one at {resolution} px "
            f"(python -m hiem_envs.perception.train --resolution {resolution})"
        )


def _bilinear_taps(side: int, r: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Source indices and weights of bilinear resampling from ``r`` to ``side`` along one axis
    (``align_corners=False``, as ``F.interpolate``): index 0, index 1, weight 0, weight 1."""
    u = ((torch.arange(side) + 0.5) * (r / side) - 0.5).clamp(min=0.0)
    i0 = u.floor().long().clamp(max=r - 1)
    w1 = u - u.floor()
    return i0, (i0 + 1).clamp(max=r - 1), 1.0 - w1, w1


def upsample_by_label(values: torch.Tensor, labels: torch.Tensor, out_labels: torch.Tensor) -> torch.Tensor:
    """Bilinear upsampling of (N, r, r) ``values`` to the side of ``out_labels``, among the source pixels whose
    label is the output pixel's only (all four where none is), so that an object's edge does not blend
    with what lies behind it.

    :param values: (N, r, r) values on the coarse grid (e.g. log-depth)
    :param labels: (N, r, r) label of each coarse pixel
    :param out_labels: (N, side, side) label of each output pixel
    """
    r, side = values.shape[-1], out_labels.shape[-1]
    i0, i1, a0, a1 = (t.to(values.device) for t in _bilinear_taps(side, r))
    num = torch.zeros(out_labels.shape, dtype=values.dtype, device=values.device)
    den = torch.zeros_like(num)
    plain = torch.zeros_like(num)
    for rows, wr in ((i0, a0), (i1, a1)):
        for cols, wc in ((i0, a0), (i1, a1)):
            w = wr[:, None] * wc[None, :]
            tap = values[:, rows[:, None], cols[None, :]]
            same = (labels[:, rows[:, None], cols[None, :]] == out_labels) * w
            num += same * tap
            den += same
            plain += w * tap
    return torch.where(den > 1e-6, num / den.clamp(min=1e-6), plain)


@torch.inference_mode()
def _predict_resized(model: PerceptionNet, rgb: np.ndarray, mirror: bool) -> tuple[np.ndarray, np.ndarray]:
    n, side = rgb.shape[0], rgb.shape[1]
    r = model.config.resolution
    device = next(model.parameters()).device
    images = torch.as_tensor(rgb).to(device).permute(0, 3, 1, 2).float().div_(255.0)
    # plain bilinear (no antialiasing) is the closest to the point-sampled renders the model was trained on
    images = F.interpolate(images, size=(r, r), mode="bilinear", align_corners=False)
    if mirror:
        images = torch.cat([images, images.flip(-1)])
    logits, log_depth = model(images.contiguous(memory_format=torch.channels_last))
    log_p = logits.log_softmax(dim=1)
    log_depth = log_depth.clamp(*model.log_depth_range())
    if mirror:
        log_p = (log_p[:n] + log_p[n:].flip(-1)) / 2
        log_depth = (log_depth[:n] + log_depth[n:].flip(-1)) / 2
    seg = F.interpolate(log_p, size=(side, side), mode="bilinear", align_corners=False).argmax(dim=1)
    depth = upsample_by_label(log_depth, log_p.argmax(dim=1), seg).exp_().clamp_(max=model.config.max_depth)
    return seg.to(torch.uint8).cpu().numpy(), depth.float().cpu().numpy()


def predict_batch(
    model: PerceptionNet, rgb: np.ndarray, batch_size: int = 1024, mirror: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Predicted segmentation (N, H, W) uint8 and depth (N, H, W) float32 for a batch of images.

    Images of the model's side go through :meth:`PerceptionNet.predict` as they are; larger ones
    (up to :data:`MAX_SCALE` times) are resized to it and the predictions back (see the module's
    docstring). For speed pass ``model.for_inference()`` (batch norms folded, channels-last).

    :param model: the network, in eval mode
    :param rgb: (N, H, W, 3) uint8 images
    :param batch_size: frames per forward pass
    :param mirror: when resizing, average the predictions of each image and of its mirror image
    """
    rgb = np.ascontiguousarray(rgb)  # torch takes no negative strides (a mirrored view)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.shape[1] != rgb.shape[2]:
        raise ValueError(f"rgb must have shape (N, H, H, 3), got {rgb.shape}")
    if model.training:
        raise RuntimeError("predict_batch() needs the model in eval mode; call model.eval() first")
    resized = rgb.shape[1] != model.config.resolution
    if resized:
        check_resolution(model.config.resolution, rgb.shape[1])
        batch_size = min(batch_size, _RESIZED_BATCH)

    def predict(part: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _predict_resized(model, part, mirror) if resized else model.predict(part)

    if len(rgb) <= batch_size:
        return predict(rgb)
    parts = [predict(rgb[i : i + batch_size]) for i in range(0, len(rgb), batch_size)]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _space_facts(space: gym.Space[Any], where: str) -> tuple[int, int, float]:
    """(resolution, n_labels, max_depth) of an ObjectSearch observation space."""
    if not isinstance(space, spaces.Dict) or not {"rgb", "segmentation", "depth"} <= set(space.spaces):
        raise TypeError(f"{where} needs a Dict observation space with 'rgb', 'segmentation' and 'depth', got {space}")
    rgb, seg, depth = space["rgb"], space["segmentation"], space["depth"]
    assert isinstance(rgb, spaces.Box) and isinstance(seg, spaces.Box) and isinstance(depth, spaces.Box)
    h, w = rgb.shape[-3], rgb.shape[-2]
    if h != w:
        raise ValueError(f"{where} needs square images, got {h}x{w}")
    return int(h), int(np.max(seg.high)) + 1, float(np.max(depth.high))


def _load_model(
    checkpoint: str | os.PathLike[str] | PerceptionNet | None, facts: tuple[int, int, float], where: str
) -> PerceptionNet:
    resolution, n_labels, max_depth = facts
    if isinstance(checkpoint, PerceptionNet):
        source = f"the model given to {where}"
        check_config(checkpoint.config, None, n_labels, max_depth, source=source)
        model = checkpoint
    else:
        model, _ = load_checkpoint(checkpoint, None, n_labels, max_depth)
        source = f"perception checkpoint {os.fspath(DEFAULT_CHECKPOINT if checkpoint is None else checkpoint)!r}"
    check_resolution(model.config.resolution, resolution, source)
    return model.eval().for_inference()


class PredictedPerception(gym.ObservationWrapper[dict[str, Any], Any, dict[str, Any]], gym.utils.RecordConstructorArgs):
    """Replace the ``segmentation`` and ``depth`` observations by the network's predictions from ``rgb``.

    The observation space is unchanged, so every policy that reads ground truth runs on the
    predictions as it is. An observation of a pose never changes, so predictions are memoised
    by image (``cache_size`` images; 0 disables it). Ground truth stays in the wrapped env
    (``env.unwrapped.table``), e.g. for evaluating the perception itself.

    :param env: an ``ObjectSearch-v0`` env (or anything with the same Dict observation space)
    :param checkpoint: a checkpoint path, a :class:`PerceptionNet`, or None for the packaged one
    :param cache_size: images whose predictions are kept
    """

    def __init__(
        self,
        env: gym.Env[dict[str, Any], Any],
        checkpoint: str | os.PathLike[str] | PerceptionNet | None = None,
        cache_size: int = 65536,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, checkpoint=checkpoint, cache_size=cache_size)
        gym.ObservationWrapper.__init__(self, env)
        self.model = _load_model(checkpoint, _space_facts(env.observation_space, "PredictedPerception"), "wrapper")
        self.cache_size = int(cache_size)
        self._cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def predict(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted (segmentation, depth) of one (H, W, 3) image.

        :param rgb: the image
        """
        key = rgb.tobytes()
        hit = self._cache.get(key)
        if hit is None:
            seg, depth = predict_batch(self.model, rgb[None])
            hit = (seg[0], depth[0])
            if self.cache_size > 0:
                if len(self._cache) >= self.cache_size:
                    self._cache.pop(next(iter(self._cache)))  # oldest first
                self._cache[key] = hit
        return hit[0].copy(), hit[1].copy()

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        """The observation with predicted ``segmentation`` and ``depth``.

        :param observation: the wrapped env's observation
        """
        out = dict(observation)
        out["segmentation"], out["depth"] = self.predict(np.asarray(observation["rgb"]))
        return out


class PredictedPerceptionVector(gym.vector.VectorObservationWrapper):
    """Batched :class:`PredictedPerception` for a Gymnasium vector env: one forward pass per step.

    :param env: a vector env of ``ObjectSearch-v0`` (Dict observations, batched)
    :param checkpoint: a checkpoint path, a :class:`PerceptionNet`, or None for the packaged one
    """

    def __init__(
        self, env: gym.vector.VectorEnv, checkpoint: str | os.PathLike[str] | PerceptionNet | None = None
    ) -> None:
        super().__init__(env)
        facts = _space_facts(env.single_observation_space, "PredictedPerceptionVector")
        self.model = _load_model(checkpoint, facts, "vector wrapper")

    def observations(self, observations: dict[str, Any]) -> dict[str, Any]:
        """Batched observations with predicted ``segmentation`` and ``depth``.

        :param observations: the vector env's batched observations
        """
        out = dict(observations)
        out["segmentation"], out["depth"] = predict_batch(self.model, np.asarray(observations["rgb"]))
        return out
