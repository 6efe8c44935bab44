"""Inference speed of the perception network: frames/s, batched, at the model's side or any side it serves.

Times ``predict_batch`` (uint8 RGB in, label ids and metric depth out, everything included)
on the fused inference copy of the network (batch norms folded, channels-last), for a few
batch sizes, plus one-frame-at-a-time calls as ``PredictedPerception`` makes them on a
single env (cache off). ``--resolution 40`` times the resized route the wrappers take on the
default env (resize, image and mirror image, label-guided upsampling). Medians over ``--rounds``;
the machine is printed with the figures. The bar of issue 5: >= 500 frames/s batched on 2 CPU cores.

Run:  python benchmarks/perception_speed.py [--threads 2] [--resolution 40] [--checkpoint PATH] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._common import git_state
from hiem_envs.perception import DEFAULT_CHECKPOINT, PerceptionConfig, PerceptionNet, load_checkpoint
from hiem_envs.perception.wrapper import check_resolution, predict_batch


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (or platform.processor())."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def machine() -> dict[str, Any]:
    """CPU, usable cores, torch threads, load average, versions."""
    return {
        "cpu": cpu_model(),
        "nproc": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "loadavg": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "git": git_state(),
    }


def frames_per_second(model: PerceptionNet, rgb: np.ndarray, batch: int, rounds: int) -> float:
    """Median frames/s of ``predict_batch`` over ``rounds`` passes over ``rgb``.

    :param model: the network (eval mode)
    :param rgb: (N, H, W, 3) uint8 frames
    :param batch: frames per forward pass
    :param rounds: timed passes
    """
    predict_batch(model, rgb[:batch], batch)  # warm-up
    rates = []
    for _ in range(rounds):
        t = time.perf_counter()
        predict_batch(model, rgb, batch)
        rates.append(len(rgb) / (time.perf_counter() - t))
    return statistics.median(rates)


def main() -> None:
    """Run the benchmark and print the figures."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    p.add_argument("--checkpoint", default=None, help=f"a checkpoint (default {DEFAULT_CHECKPOINT}, else random)")
    p.add_argument("--resolution", type=int, default=None, help="image side (default: the model's)")
    p.add_argument("--frames", type=int, default=4096)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--json", default=None, help="also write the figures here")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    ckpt = args.checkpoint or (DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.exists() else None)
    model = load_checkpoint(ckpt)[0] if ckpt else PerceptionNet(PerceptionConfig()).eval()
    r = args.resolution or model.config.resolution
    check_resolution(model.config.resolution, r)
    rgb = np.random.default_rng(0).integers(0, 256, (args.frames, r, r, 3), dtype=np.uint8)
    fast = model.for_inference()
    out: dict[str, Any] = {"checkpoint": str(ckpt) if ckpt else "random weights", "resolution": r}
    out["model_resolution"] = model.config.resolution
    out["params"] = sum(t.numel() for t in model.parameters())
    out["batched_fps"] = {b: round(frames_per_second(fast, rgb, b, args.rounds)) for b in (64, 256, 1024)}
    out["unfused_fps_1024"] = round(frames_per_second(model, rgb, 1024, args.rounds))
    one = rgb[:200]
    t = time.perf_counter()
    for i in range(len(one)):
        predict_batch(fast, one[i : i + 1])
    out["single_frame_fps"] = round(len(one) / (time.perf_counter() - t))
    out["machine"] = machine()
    print(json.dumps(out, indent=1))
    best = max(out["batched_fps"].values())
    print(f"batched inference at {r}x{r}: {best} frames/s on {out['machine']['cpu']} ({args.threads} threads)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
