"""Segmentation and depth metrics, accumulated over batches."""

from __future__ import annotations

from typing import Any

import numpy as np


class PerceptionMetrics:
    """Confusion matrix and depth error sums, accumulated batch by batch.

    mean IoU averages the IoU of the labels present in the ground truth of everything seen
    (a label never seen contributes nothing); AbsRel is ``mean(|pred - gt| / gt)`` and RMSE is
    ``sqrt(mean((pred - gt)^2))`` over all pixels, in metres.

    :param n_labels: number of segmentation labels
    """

    def __init__(self, n_labels: int) -> None:
        self.n_labels = n_labels
        self.confusion = np.zeros((n_labels, n_labels), dtype=np.int64)
        self.abs_rel = 0.0
        self.sq_err = 0.0
        self.pixels = 0

    def update(
        self, seg_pred: np.ndarray, seg_true: np.ndarray, depth_pred: np.ndarray, depth_true: np.ndarray
    ) -> None:
        """Add a batch.

        :param seg_pred: predicted label ids, any shape
        :param seg_true: true label ids, same shape
        :param depth_pred: predicted depth in metres, same shape
        :param depth_true: true depth in metres (> 0), same shape
        """
        t = seg_true.astype(np.int64).ravel()
        p = seg_pred.astype(np.int64).ravel()
        self.confusion += np.bincount(t * self.n_labels + p, minlength=self.n_labels**2).reshape(
            self.n_labels, self.n_labels
        )
        dp = depth_pred.astype(np.float64).ravel()
        dt = np.maximum(depth_true.astype(np.float64).ravel(), 1e-3)
        self.abs_rel += float(np.sum(np.abs(dp - dt) / dt))
        self.sq_err += float(np.sum((dp - dt) ** 2))
        self.pixels += dt.size

    def iou(self) -> np.ndarray:
        """IoU per label, NaN for labels absent from the ground truth."""
        inter = np.diag(self.confusion).astype(np.float64)
        union = self.confusion.sum(0) + self.confusion.sum(1) - inter
        present = self.confusion.sum(1) > 0
        return np.where(present, inter / np.maximum(union, 1), np.nan)

    def compute(self) -> dict[str, Any]:
        """``miou``, ``pixel_accuracy``, ``abs_rel``, ``rmse`` and ``iou_per_label`` (label id -> IoU)."""
        iou = self.iou()
        total = max(int(self.confusion.sum()), 1)
        pixels = max(self.pixels, 1)
        return {
            "miou": float(np.nanmean(iou)) if np.isfinite(iou).any() else 0.0,
            "pixel_accuracy": float(np.trace(self.confusion) / total),
            "abs_rel": self.abs_rel / pixels,
            "rmse": float(np.sqrt(self.sq_err / pixels)),
            "iou_per_label": {int(i): float(v) for i, v in enumerate(iou) if np.isfinite(v)},
        }
