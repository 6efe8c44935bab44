"""Learned perception: semantic segmentation and depth predicted from RGB (paper, section III-D).

- :func:`generate_dataset` renders (rgb, segmentation, depth) from free poses of generated
  scenes, split by scene into train / val / test.
- :class:`PerceptionNet`, a small encoder-decoder (shared encoder, segmentation and depth heads).
- ``python -m hiem_envs.perception.train`` trains it (checkpoints every epoch, ``--resume``).
- :class:`PredictedPerception` wraps an ``ObjectSearch-v0`` env so that its ``segmentation``
  and ``depth`` observations are the network's predictions (``PredictedPerceptionVector`` for
  Gymnasium vector envs; ``hiem_envs.perception.sb3.VecPredictedPerception`` for SB3 VecEnvs).
  A model serves its own image side and larger ones up to twice it by resizing
  (:func:`servable_resolutions`): the packaged 32-px model serves the default 40-px env.

The packaged ``perception_32.pt`` (60 training scenes; 25 epochs, then 6 more with the AbsRel term, see
docs/environment.md) scores on 8 test scenes never seen in training, against the env's ground truth at each side
(``benchmarks/perception_accuracy.py --resolution N``): at 32 px mIoU 0.968, pixel accuracy 0.997,
depth AbsRel 0.094, RMSE 0.19 m; at the default 40 px (resized) mIoU 0.908, pixel accuracy 0.988,
AbsRel 0.096, RMSE 0.21 m. About 10 % of frames face a wall closer than the floor's first visible
point: one uniform colour whatever the distance, so depth there is ambiguous.
"""

from hiem_envs.perception.checkpoint import (
    DEFAULT_CHECKPOINT,
    CheckpointError,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from hiem_envs.perception.dataset import DatasetConfig, PerceptionSplit, generate_dataset, load_split, render_scene
from hiem_envs.perception.metrics import PerceptionMetrics
from hiem_envs.perception.model import PerceptionConfig, PerceptionNet
from hiem_envs.perception.wrapper import (
    PredictedPerception,
    PredictedPerceptionVector,
    check_resolution,
    predict_batch,
    servable_resolutions,
)

__all__ = [
    "DEFAULT_CHECKPOINT",
    "CheckpointError",
    "DatasetConfig",
    "PerceptionConfig",
    "PerceptionMetrics",
    "PerceptionNet",
    "PerceptionSplit",
    "PredictedPerception",
    "PredictedPerceptionVector",
    "check_resolution",
    "generate_dataset",
    "load_checkpoint",
    "load_split",
    "predict_batch",
    "read_checkpoint",
    "render_scene",
    "save_checkpoint",
    "servable_resolutions",
]
