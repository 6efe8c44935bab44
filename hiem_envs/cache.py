"""Rendered observations of every pose, in memory and optionally on disk.

The observation of a pose never changes, so each pose is rendered once. A disk cache file is
keyed by everything that changes the picture (scene spec, camera, renderer, robot radius,
package version) and carries a checksum: a stale, corrupt or truncated file is detected,
reported with a warning and rebuilt, never used.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hiem_envs.scenes.catalogue import N_LABELS

CACHE_MODES = ("memory", "disk", "none")
# Part of every key: bump it whenever the same spec and camera draw different pictures, so that
# stale disk caches are rebuilt (2: bodies chunked at pybullet's real limit, every part drawn).
_FORMAT = 2


def default_cache_dir() -> Path:
    """``$HIEM_CACHE_DIR``, else ``$XDG_CACHE_HOME/hiem``, else ``~/.cache/hiem``."""
    if os.environ.get("HIEM_CACHE_DIR"):
        return Path(os.environ["HIEM_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "hiem"


def cache_key(**parts: Any) -> str:
    """A stable hash of everything that changes the rendered pictures.

    :param parts: JSON-serialisable values (dataclasses are turned into dicts)
    """
    norm = {k: asdict(v) if hasattr(v, "__dataclass_fields__") else v for k, v in parts.items()}
    text = json.dumps(norm, sort_keys=True, default=str)
    return hashlib.sha256(f"{_FORMAT}:{text}".encode()).hexdigest()[:32]


@dataclass
class ObservationTable:
    """Observations of every pose, and each label's share of every image.

    :param rgb: (n_poses, H, W, 3) uint8, or None when images are not kept
    :param segmentation: (n_poses, H, W) uint8, or None
    :param depth: (n_poses, H, W) float32, or None
    :param areas: (n_poses, n_labels) float32, each label's share of the image
    """

    rgb: np.ndarray | None
    segmentation: np.ndarray | None
    depth: np.ndarray | None
    areas: np.ndarray

    @property
    def nbytes(self) -> int:
        """Memory held by the arrays."""
        return sum(a.nbytes for a in (self.rgb, self.segmentation, self.depth, self.areas) if a is not None)


def label_areas(segmentation: np.ndarray, n_labels: int = N_LABELS) -> np.ndarray:
    """Share of the image covered by each label, (n_images, n_labels) float32.

    :param segmentation: (n_images, H, W) label ids, or one (H, W) image
    :param n_labels: number of labels
    """
    seg = np.asarray(segmentation)
    if seg.ndim == 2:
        seg = seg[None]
    n = seg.shape[0]
    pixels = seg.shape[1] * seg.shape[2]
    flat = seg.reshape(n, -1).astype(np.int64) + (np.arange(n, dtype=np.int64) * n_labels)[:, None]
    counts = np.bincount(flat.ravel(), minlength=n * n_labels).reshape(n, n_labels)
    return (counts / pixels).astype(np.float32)


Renderer = Callable[[int], tuple[np.ndarray, np.ndarray, np.ndarray]]


def render_all(render: Renderer, n_poses: int, resolution: int, keep_images: bool) -> ObservationTable:
    """Render every pose once.

    :param render: pose index -> (rgb, segmentation, depth)
    :param n_poses: number of poses
    :param resolution: image size
    :param keep_images: keep the images (else only the label areas)
    """
    seg = np.empty((n_poses, resolution, resolution), dtype=np.uint8)
    rgb = np.empty((n_poses, resolution, resolution, 3), dtype=np.uint8) if keep_images else None
    depth = np.empty((n_poses, resolution, resolution), dtype=np.float32) if keep_images else None
    for i in range(n_poses):
        c, s, d = render(i)
        seg[i] = s
        if rgb is not None and depth is not None:
            rgb[i] = c
            depth[i] = d
    return ObservationTable(rgb, seg if keep_images else None, depth, label_areas(seg))


def _checksum(arrays: dict[str, np.ndarray]) -> int:
    crc = 0
    for name in sorted(arrays):
        crc = zlib.crc32(np.ascontiguousarray(arrays[name]).data, crc)
    return crc


def load_table(path: Path, key: str, n_poses: int, resolution: int) -> ObservationTable | None:
    """Read a cache file; None (with a warning) when it is missing its key, stale or corrupt.

    :param path: the file
    :param key: the expected cache key
    :param n_poses: expected number of poses
    :param resolution: expected image size
    """
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            arrays = {k: data[k] for k in ("rgb", "segmentation", "depth")}
    except Exception as e:  # truncated zip, bad JSON, missing member: all mean "rebuild"
        warnings.warn(f"hiem: cache file {path} is unreadable ({e}); rebuilding it", stacklevel=3)
        return None
    expected = {"key": key, "format": _FORMAT}
    shapes_ok = arrays["segmentation"].shape == (n_poses, resolution, resolution)
    if any(meta.get(k) != v for k, v in expected.items()) or not shapes_ok:
        warnings.warn(f"hiem: cache file {path} is stale; rebuilding it", stacklevel=3)
        return None
    if meta.get("crc32") != _checksum(arrays):
        warnings.warn(f"hiem: cache file {path} is corrupt (checksum mismatch); rebuilding it", stacklevel=3)
        return None
    return ObservationTable(arrays["rgb"], arrays["segmentation"], arrays["depth"], label_areas(arrays["segmentation"]))


def save_table(path: Path, key: str, table: ObservationTable) -> None:
    """Write a cache file atomically (readers never see a half-written file).

    :param path: the file
    :param key: its cache key
    :param table: observations with images
    """
    assert table.rgb is not None and table.segmentation is not None and table.depth is not None
    arrays = {"rgb": table.rgb, "segmentation": table.segmentation, "depth": table.depth}
    meta = json.dumps({"key": key, "format": _FORMAT, "crc32": _checksum(arrays)})
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, meta=np.array(meta), **arrays)  # type: ignore[arg-type]
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
