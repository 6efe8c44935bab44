"""Training the perception network: ``python -m hiem_envs.perception.train`` (or ``examples/train_perception.py``).

Generates the dataset first when it is missing, trains with a progress bar, writes
``last.pt`` after every epoch and ``best.pt`` at the best validation mIoU, resumes from
``last.pt`` with ``--resume``, and reports test-scene metrics at the end.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from hiem_envs.cache import default_cache_dir
from hiem_envs.perception.checkpoint import DEFAULT_CHECKPOINT, check_config, load_checkpoint, save_checkpoint
from hiem_envs.perception.dataset import DatasetConfig, PerceptionSplit, generate_dataset, load_split
from hiem_envs.perception.metrics import PerceptionMetrics
from hiem_envs.perception.model import MIN_DEPTH, PerceptionConfig, PerceptionNet
from hiem_envs.perception.wrapper import predict_batch


@dataclass
class TrainConfig:
    """Optimisation settings.

    :param epochs: passes over the training split
    :param batch_size: frames per step
    :param lr: peak learning rate (AdamW; linear warm-up, then cosine decay to 5 %)
    :param weight_decay: AdamW weight decay
    :param depth_weight: weight of the log-depth L1 loss against the segmentation cross-entropy
    :param abs_rel_weight: weight of an extra AbsRel loss term (|pred - gt| / gt, the metric itself)
    :param class_weight_power: cross-entropy label weights are frequency ** -power (0: unweighted)
    :param seed: seed of initialisation, shuffling and augmentation
    :param max_steps_per_epoch: cut epochs short (for quick runs); None for full epochs
    """

    epochs: int = 20
    batch_size: int = 64
    lr: float = 3e-3
    weight_decay: float = 1e-4
    depth_weight: float = 1.0
    abs_rel_weight: float = 0.0
    class_weight_power: float = 0.5
    seed: int = 0
    max_steps_per_epoch: int | None = None


def _progress(total: int, desc: str, enabled: bool) -> Any:
    if not enabled:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc=desc, unit="batch", leave=False)


def class_weights(segmentation: np.ndarray, n_labels: int, power: float) -> torch.Tensor:
    """Cross-entropy weights frequency ** -power, normalised to mean 1 over the labels present.

    :param segmentation: training label ids
    :param n_labels: number of labels
    :param power: 0 gives equal weights
    """
    counts = np.bincount(segmentation.ravel(), minlength=n_labels).astype(np.float64)
    present = counts > 0
    w = np.zeros(n_labels)
    w[present] = (counts[present] / counts.sum()) ** -power
    w[present] /= w[present].mean()
    return torch.as_tensor(w, dtype=torch.float32)


def _batch(split: PerceptionSplit, idx: np.ndarray, flip: np.ndarray | None) -> tuple[torch.Tensor, ...]:
    rgb = torch.from_numpy(split.rgb[idx]).permute(0, 3, 1, 2).float().div_(255.0)
    seg = torch.from_numpy(split.segmentation[idx]).long()
    depth = torch.from_numpy(split.depth[idx].astype(np.float32))
    if flip is not None and flip.any():
        f = torch.from_numpy(flip)
        rgb[f] = rgb[f].flip(-1)
        seg[f] = seg[f].flip(-1)
        depth[f] = depth[f].flip(-1)
    return rgb, seg, depth


def perception_loss(
    model: PerceptionNet,
    rgb: torch.Tensor,
    seg: torch.Tensor,
    depth: torch.Tensor,
    weights: torch.Tensor | None,
    depth_weight: float,
    abs_rel_weight: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Cross-entropy plus ``depth_weight`` times L1 on log-depth plus ``abs_rel_weight`` times AbsRel.

    :param model: the network
    :param rgb: (N, 3, H, W) float images in [0, 1]
    :param seg: (N, H, W) long label ids
    :param depth: (N, H, W) float metres
    :param weights: cross-entropy label weights, or None
    :param depth_weight: weight of the log-depth term
    :param abs_rel_weight: weight of the AbsRel term
    """
    logits, log_depth = model(rgb)
    ce = F.cross_entropy(logits, seg, weight=weights)
    target = depth.clamp(min=MIN_DEPTH).log()
    l1 = (log_depth - target).abs().mean()
    loss = ce + depth_weight * l1
    parts = {"ce": float(ce.detach()), "depth_l1": float(l1.detach())}
    if abs_rel_weight:
        lo, hi = model.log_depth_range()
        rel = ((log_depth.clamp(lo, hi).exp() - depth).abs() / depth.clamp(min=MIN_DEPTH)).mean()
        loss = loss + abs_rel_weight * rel
        parts["abs_rel"] = float(rel.detach())
    return loss, parts


def evaluate(
    model: PerceptionNet, split: PerceptionSplit, batch_size: int = 512, mirror: bool = True
) -> dict[str, Any]:
    """Metrics of the model on a split (mIoU over labels present, pixel accuracy, AbsRel, RMSE).

    The split may be at any side the model serves (:func:`~hiem_envs.perception.wrapper.predict_batch`
    resizes), and is scored at its own side.

    :param model: the network (evaluated in eval mode; its mode is restored)
    :param split: the frames
    :param batch_size: frames per forward pass
    :param mirror: when resizing, average the predictions of each image and of its mirror image
    """
    was_training = model.training
    model.eval()
    metrics = PerceptionMetrics(model.config.n_labels)
    try:
        for idx in split.batches(batch_size):
            seg, depth = predict_batch(model, split.rgb[idx], batch_size, mirror)
            metrics.update(seg, split.segmentation[idx], depth, split.depth[idx])
    finally:
        model.train(was_training)
    return metrics.compute()


def _lr_at(step: int, total: int, peak: float) -> float:
    warm = max(1, min(200, total // 20))
    if step < warm:
        return peak * (step + 1) / warm
    t = (step - warm) / max(1, total - warm)
    return peak * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * min(t, 1.0))))


def fit(
    model: PerceptionNet,
    train: PerceptionSplit,
    val: PerceptionSplit | None,
    config: TrainConfig,
    out_dir: str | os.PathLike[str] | None = None,
    resume: bool = False,
    progress: bool = True,
    verbose: bool = True,
) -> list[dict[str, Any]]:
    """Train the model; return the per-epoch history (mean losses, validation metrics).

    :param model: the network, trained in place
    :param train: the training split
    :param val: the validation split, or None to skip validation
    :param config: optimisation settings
    :param out_dir: where ``last.pt`` (every epoch) and ``best.pt`` go; nothing is written when None
    :param resume: continue from ``out_dir/last.pt`` (weights, optimiser, epoch, history)
    :param progress: show progress bars
    :param verbose: print one summary line per epoch
    """
    torch.manual_seed(config.seed)
    out = Path(out_dir) if out_dir is not None else None
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    weights = class_weights(train.segmentation, model.config.n_labels, config.class_weight_power)
    history: list[dict[str, Any]] = []
    start_epoch = 0
    if resume:
        if out is None or not (out / "last.pt").exists():
            raise FileNotFoundError(f"--resume: no checkpoint {str(out / 'last.pt') if out else 'last.pt'!r} to resume")
        loaded, state = load_checkpoint(out / "last.pt")
        check_config(loaded.config, model.config.resolution, model.config.n_labels, model.config.max_depth)
        model.load_state_dict(loaded.state_dict())
        if state.get("optimizer"):
            opt.load_state_dict(state["optimizer"])
        start_epoch = int(state["epoch"])
        history = list(state["metrics"].get("history", []))
    steps_per_epoch = math.ceil(len(train) / config.batch_size)
    if config.max_steps_per_epoch is not None:
        steps_per_epoch = min(steps_per_epoch, config.max_steps_per_epoch)
    total = steps_per_epoch * config.epochs
    best = max((h.get("val", {}).get("miou", -1.0) for h in history), default=-1.0)
    for epoch in range(start_epoch, config.epochs):
        rng = np.random.default_rng([config.seed, epoch])
        model.train()
        sums = {"loss": 0.0, "ce": 0.0, "depth_l1": 0.0, "abs_rel": 0.0}
        steps = 0
        t0 = time.perf_counter()
        bar = _progress(steps_per_epoch, f"epoch {epoch + 1}/{config.epochs}", progress)
        for idx in train.batches(config.batch_size, rng):
            if steps >= steps_per_epoch:
                break
            for group in opt.param_groups:
                group["lr"] = _lr_at(epoch * steps_per_epoch + steps, total, config.lr)
            rgb, seg, depth = _batch(train, idx, rng.random(len(idx)) < 0.5)
            loss, parts = perception_loss(model, rgb, seg, depth, weights, config.depth_weight, config.abs_rel_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sums["loss"] += float(loss.detach())
            for k, v in parts.items():
                sums[k] += v
            steps += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        if bar is not None:
            bar.close()
        record: dict[str, Any] = {k: v / max(steps, 1) for k, v in sums.items()}
        record.update(epoch=epoch + 1, seconds=time.perf_counter() - t0)
        if val is not None:
            metrics = evaluate(model, val)
            record["val"] = {k: v for k, v in metrics.items() if k != "iou_per_label"}
        history.append(record)
        if verbose:
            v = record.get("val", {})
            print(
                f"epoch {epoch + 1}: loss {record['loss']:.4f} ({record['seconds']:.0f} s)"
                + (
                    f"  val mIoU {v['miou']:.3f} acc {v['pixel_accuracy']:.3f}"
                    f" AbsRel {v['abs_rel']:.3f} RMSE {v['rmse']:.3f}"
                    if v
                    else ""
                ),
                flush=True,
            )
        if out is not None:
            meta = {"history": history, "train": asdict(config)}
            save_checkpoint(out / "last.pt", model, opt, epoch + 1, meta)
            score = record.get("val", {}).get("miou", -1.0)
            if val is None or score > best:
                best = score
                save_checkpoint(out / "best.pt", model, None, epoch + 1, meta)
    return history


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Train the perception network (segmentation + depth from RGB).")
    p.add_argument(
        "--data",
        default=str(default_cache_dir() / "perception-data-32"),
        help="dataset directory (generated when missing; default under the hiem cache directory)",
    )
    p.add_argument("--out", default="runs/perception", help="checkpoint directory (last.pt, best.pt)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--epochs", type=int, default=TrainConfig.epochs)
    p.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    p.add_argument("--lr", type=float, default=TrainConfig.lr)
    p.add_argument("--depth-weight", type=float, default=TrainConfig.depth_weight)
    p.add_argument("--abs-rel-weight", type=float, default=TrainConfig.abs_rel_weight)
    p.add_argument("--class-weight-power", type=float, default=TrainConfig.class_weight_power)
    p.add_argument("--max-steps-per-epoch", type=int, default=None, help="cut epochs short (quick runs)")
    p.add_argument("--width", type=int, default=PerceptionConfig.width, help="channels of the first stage")
    p.add_argument("--seed", type=int, default=0, help="seed of the dataset and of training")
    p.add_argument("--resolution", type=int, default=32)
    p.add_argument("--train-scenes", type=int, default=DatasetConfig.n_train)
    p.add_argument("--val-scenes", type=int, default=DatasetConfig.n_val)
    p.add_argument("--test-scenes", type=int, default=DatasetConfig.n_test)
    p.add_argument("--poses-per-scene", type=int, default=DatasetConfig.poses_per_scene)
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    p.add_argument("--export", default=None, help=f"copy best.pt here at the end (e.g. {DEFAULT_CHECKPOINT})")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status.

    :param argv: arguments (``sys.argv[1:]`` when None)
    """
    args = _parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    progress = not args.no_progress
    data = Path(args.data)
    if not all((data / f"{s}.npz").exists() for s in ("train", "val", "test")):
        print(f"generating the dataset in {data} ...", flush=True)
        dcfg = DatasetConfig(
            seed=args.seed,
            n_train=args.train_scenes,
            n_val=args.val_scenes,
            n_test=args.test_scenes,
            poses_per_scene=args.poses_per_scene,
            resolution=args.resolution,
        )
        generate_dataset(data, dcfg, progress=progress)
    train, val = load_split(data / "train.npz"), load_split(data / "val.npz")
    if train.rgb.shape[1] != args.resolution:
        raise SystemExit(f"{data} holds {train.rgb.shape[1]}x{train.rgb.shape[1]} images, not {args.resolution}")
    print(f"train {len(train)} frames / val {len(val)} frames", flush=True)
    model = PerceptionNet(PerceptionConfig(resolution=args.resolution, width=args.width))
    tcfg = TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        depth_weight=args.depth_weight,
        abs_rel_weight=args.abs_rel_weight,
        class_weight_power=args.class_weight_power,
        seed=args.seed,
        max_steps_per_epoch=args.max_steps_per_epoch,
    )
    out = Path(args.out)
    fit(model, train, val, tcfg, out, resume=args.resume, progress=progress)
    best, state = load_checkpoint(out / "best.pt")
    test = load_split(data / "test.npz")
    metrics = evaluate(best, test)
    summary = {k: v for k, v in metrics.items() if k != "iou_per_label"}
    print("test scenes:", json.dumps({k: round(v, 4) for k, v in summary.items()}), flush=True)
    (out / "test_metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    if args.export:
        # the shipped checkpoint: weights and config only, with its test-scene figures
        shipped = {"test": summary, "history": state["metrics"]["history"]}
        save_checkpoint(args.export, best, None, state["epoch"], shipped)
        print(f"exported {out / 'best.pt'} -> {args.export}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
