"""Accuracy of the perception network on the held-out test scenes, at any resolution it serves.

Renders the test scenes of the packaged model's dataset (``DatasetConfig(seed=0)``: 8 generated
scenes never seen in training, the same 400 poses each at every resolution) at ``--resolution``
from the env itself (float32 depth, as the observations carry it), predicts them as the wrappers
do (``predict_batch``: as they are at the model's side, resized above it) and scores them against
that ground truth at that resolution. The bars of issues 5 and 19: mIoU >= 0.7, depth AbsRel <= 0.1.

Run:  python benchmarks/perception_accuracy.py --resolution 40 [--checkpoint PATH] [--no-mirror] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.perception_speed import machine
from hiem_envs import N_LABELS
from hiem_envs.envs.object_search import DEFAULT_RESOLUTION
from hiem_envs.perception import DEFAULT_CHECKPOINT, DatasetConfig, PerceptionSplit, load_checkpoint
from hiem_envs.perception.dataset import SPLITS, render_split
from hiem_envs.perception.train import evaluate
from hiem_envs.perception.wrapper import check_resolution

BARS = {"miou": 0.7, "abs_rel": 0.1}


def main() -> None:
    """Render, predict, score, print the figures (and the machine)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolution", type=int, default=DEFAULT_RESOLUTION, help="image side the env renders")
    p.add_argument("--checkpoint", default=None, help=f"a checkpoint (default {DEFAULT_CHECKPOINT})")
    p.add_argument("--seed", type=int, default=0, help="the dataset seed whose test scenes are scored")
    p.add_argument("--scenes", type=int, default=None, help="score only the first N test scenes (quick runs)")
    p.add_argument("--poses-per-scene", type=int, default=DatasetConfig.poses_per_scene)
    p.add_argument("--no-mirror", action="store_true", help="when resizing, do not average with the mirror image")
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    p.add_argument("--json", default=None, help="also write the figures here")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    model, _ = load_checkpoint(args.checkpoint, n_labels=N_LABELS)
    check_resolution(model.config.resolution, args.resolution)  # before rendering anything
    config = DatasetConfig(
        seed=args.seed,
        resolution=args.resolution,
        max_depth=model.config.max_depth,
        poses_per_scene=args.poses_per_scene,
    )
    scenes = config.split_seeds()["test"][: args.scenes]
    t = time.perf_counter()
    arrays = render_split(scenes, config, SPLITS.index("test"), progress=True, desc=f"rendering at {args.resolution}")
    render_s = time.perf_counter() - t
    split = PerceptionSplit(arrays["rgb"], arrays["segmentation"], arrays["depth"], arrays["scene"])
    t = time.perf_counter()
    metrics = evaluate(model.for_inference(), split, mirror=not args.no_mirror)
    resized = args.resolution != model.config.resolution
    out: dict[str, Any] = {
        "checkpoint": str(args.checkpoint or DEFAULT_CHECKPOINT),
        "model_resolution": model.config.resolution,
        "resolution": args.resolution,
        "route": ("resized, mirror-averaged" if not args.no_mirror else "resized") if resized else "as rendered",
        "scenes": scenes,
        "frames": len(split),
        **{k: round(v, 4) for k, v in metrics.items() if k != "iou_per_label"},
        "bars_met": metrics["miou"] >= BARS["miou"] and metrics["abs_rel"] <= BARS["abs_rel"],
        "render_s": round(render_s, 1),
        "predict_and_score_s": round(time.perf_counter() - t, 1),
        "machine": machine(),
    }
    print(json.dumps(out, indent=1))
    print(
        f"{out['resolution']} px ({out['route']}, {model.config.resolution}-px model): mIoU {out['miou']:.3f}, "
        f"pixel accuracy {out['pixel_accuracy']:.3f}, AbsRel {out['abs_rel']:.3f}, RMSE {out['rmse']:.2f} m "
        f"on {len(scenes)} test scenes ({len(split)} frames); bars {'met' if out['bars_met'] else 'MISSED'}"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
