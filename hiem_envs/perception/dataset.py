"""Perception data: (rgb, segmentation, depth) rendered from free poses of generated scenes.

Scenes are split by scene (never by frame) into train / validation / test, so that test
metrics are measured on scenes the model never saw. Each split is one ``.npz`` file (uint8
rgb and segmentation, float16 depth, deflate-compressed) whose bytes depend only on the
arguments: the zip entries carry a fixed timestamp, so the same seed gives the same file.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from hiem_envs.scenes.spec import SceneSpec

SPLITS = ("train", "val", "test")
DATASET_FORMAT = "hiem-perception-data"
DATASET_FORMAT_VERSION = 1
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)
_T = TypeVar("_T")


@dataclass
class DatasetConfig:
    """What a perception dataset is made of.

    :param seed: seed of the scene seeds and of the pose subsets
    :param n_train: number of training scenes
    :param n_val: number of validation scenes
    :param n_test: number of test scenes
    :param poses_per_scene: free poses sampled per scene (all of them when the scene has fewer)
    :param resolution: image side in pixels
    :param max_depth: depth clipping distance in metres
    :param scene_seeds: explicit scene seeds per split; drawn from ``seed`` when empty
    """

    seed: int = 0
    n_train: int = 60
    n_val: int = 6
    n_test: int = 8
    poses_per_scene: int = 400
    resolution: int = 32
    max_depth: float = 10.0
    scene_seeds: dict[str, list[int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("n_train", "n_val", "n_test"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.poses_per_scene < 1:
            raise ValueError(f"poses_per_scene must be >= 1, got {self.poses_per_scene}")

    def split_seeds(self) -> dict[str, list[int]]:
        """Scene seeds of each split, drawn without repetition from ``seed``."""
        if self.scene_seeds:
            return {k: list(v) for k, v in self.scene_seeds.items()}
        rng = np.random.default_rng([self.seed, 0x5CE7E])
        total = self.n_train + self.n_val + self.n_test
        seeds = [int(s) for s in rng.choice(1_000_000, size=total, replace=False)]
        a, b = self.n_train, self.n_train + self.n_val
        return {"train": seeds[:a], "val": seeds[a:b], "test": seeds[b:]}


def render_scene(
    scene: int | SceneSpec, resolution: int = 32, max_depth: float = 10.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rendered (rgb, segmentation, depth) of every free pose of a scene.

    :param scene: an int seed of a generated scene, or a scene spec
    :param resolution: image side in pixels
    :param max_depth: depth clipping distance in metres
    """
    from hiem_envs.envs.object_search import ObjectSearchEnv

    env = ObjectSearchEnv(scene=scene, resolution=resolution, max_depth=max_depth, cache="memory")
    try:
        table = env.table
        assert table.rgb is not None and table.segmentation is not None and table.depth is not None
        return table.rgb, table.segmentation, table.depth
    finally:
        env.close()


def _progress(items: Sequence[_T], desc: str, enabled: bool) -> Iterable[_T]:
    if not enabled:
        return items
    try:
        from tqdm.auto import tqdm
    except ImportError:  # tqdm is optional
        return items
    return tqdm(items, desc=desc, unit="scene")


def write_npz(path: str | os.PathLike[str], arrays: dict[str, np.ndarray]) -> None:
    """Write arrays as a compressed ``.npz`` whose bytes depend only on the arrays.

    :param path: output file; written to a temporary name first, then renamed
    :param arrays: name -> array (no object arrays)
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())
    os.replace(tmp, path)


def render_split(
    scenes: Sequence[int | SceneSpec], config: DatasetConfig, split_index: int, progress: bool = False, desc: str = ""
) -> dict[str, np.ndarray]:
    """Frames of one split: ``config.poses_per_scene`` free poses drawn per scene, float32 depth.

    The poses drawn depend on ``config.seed``, the split and the scene's place in it, not on the
    resolution, so a split rendered at another resolution shows the same views.

    :param scenes: the split's scenes (int seeds or specs)
    :param config: what to render (resolution, depth clipping, poses per scene, seed)
    :param split_index: the split's index in :data:`SPLITS` (seeds the pose draws)
    :param progress: show a tqdm progress bar
    :param desc: the progress bar's text
    """
    rgbs, segs, depths, scene_ids, pose_ids = [], [], [], [], []
    for i, scene in enumerate(_progress(scenes, desc, progress)):
        rgb, seg, depth = render_scene(scene, config.resolution, config.max_depth)
        rng = np.random.default_rng([config.seed, split_index, i])
        n = rgb.shape[0]
        idx = np.sort(rng.choice(n, size=min(n, config.poses_per_scene), replace=False))
        rgbs.append(rgb[idx])
        segs.append(seg[idx])
        depths.append(depth[idx])
        scene_ids.append(np.full(len(idx), scene if isinstance(scene, int) else -1, dtype=np.int64))
        pose_ids.append(idx.astype(np.int32))
    return {
        "rgb": np.concatenate(rgbs),
        "segmentation": np.concatenate(segs),
        "depth": np.concatenate(depths),
        "scene": np.concatenate(scene_ids),
        "pose": np.concatenate(pose_ids),
    }


def generate_dataset(
    out_dir: str | os.PathLike[str],
    config: DatasetConfig | None = None,
    scenes: dict[str, Sequence[int | SceneSpec]] | None = None,
    progress: bool = True,
) -> dict[str, Path]:
    """Render a perception dataset and write ``{train,val,test}.npz`` and ``meta.json``.

    :param out_dir: output directory (created if needed)
    :param config: what to render; ``DatasetConfig()`` when None
    :param scenes: explicit scenes per split instead of drawn seeds (e.g. small specs for tests)
    :param progress: show a tqdm progress bar per split
    """
    config = config or DatasetConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    split_scenes: dict[str, Sequence[int | SceneSpec]] = dict(scenes if scenes is not None else config.split_seeds())
    paths: dict[str, Path] = {}
    meta: dict[str, Any] = {"format": DATASET_FORMAT, "version": DATASET_FORMAT_VERSION, "config": asdict(config)}
    for split_index, split in enumerate(SPLITS):
        items = list(split_scenes[split])
        arrays = render_split(items, config, split_index, progress, f"rendering {split}")
        arrays["depth"] = arrays["depth"].astype(np.float16)
        paths[split] = out / f"{split}.npz"
        write_npz(paths[split], arrays)
        meta[split] = {
            "frames": len(arrays["rgb"]),
            "scenes": [s if isinstance(s, int) else s.name for s in items],
        }
    (out / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return paths


@dataclass
class PerceptionSplit:
    """One split of a perception dataset in memory.

    :param rgb: (N, H, W, 3) uint8
    :param segmentation: (N, H, W) uint8
    :param depth: (N, H, W) float16 metres
    :param scene: (N,) scene seed of each frame (-1 for a spec without a seed)
    """

    rgb: np.ndarray
    segmentation: np.ndarray
    depth: np.ndarray
    scene: np.ndarray

    def __len__(self) -> int:
        return int(self.rgb.shape[0])

    def batches(self, batch_size: int, rng: np.random.Generator | None = None) -> Iterator[np.ndarray]:
        """Index arrays of consecutive batches, shuffled when ``rng`` is given.

        :param batch_size: frames per batch
        :param rng: shuffles the order when given
        """
        order = rng.permutation(len(self)) if rng is not None else np.arange(len(self))
        for start in range(0, len(self), batch_size):
            yield order[start : start + batch_size]


def load_split(path: str | os.PathLike[str]) -> PerceptionSplit:
    """Load one split file written by :func:`generate_dataset`.

    :param path: a ``{train,val,test}.npz`` file
    """
    if not os.path.exists(path):
        raise FileNotFoundError(f"perception data file {os.fspath(path)!r} does not exist; generate it first")
    with np.load(path, allow_pickle=False) as data:
        missing = {"rgb", "segmentation", "depth", "scene"} - set(data.files)
        if missing:
            raise ValueError(f"{os.fspath(path)!r} is not a perception data file: missing {sorted(missing)}")
        return PerceptionSplit(data["rgb"], data["segmentation"], data["depth"], data["scene"])
