"""ObjectSearch-v0: find an object named by its semantic label in an indoor scene."""

from __future__ import annotations

import operator
import os
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from hiem_envs import __version__
from hiem_envs.cache import (
    CACHE_MODES,
    ObservationTable,
    cache_key,
    default_cache_dir,
    load_table,
    render_all,
    save_table,
)
from hiem_envs.grid import ACTIONS, N_ACTIONS, N_HEADINGS, PoseGrid, clearance_mask, largest_component, obstacle_boxes
from hiem_envs.memory import check_memory
from hiem_envs.scenes.catalogue import LABELS, N_LABELS, label_id
from hiem_envs.scenes.layout import ROBOT_HEIGHT, ROBOT_RADIUS
from hiem_envs.scenes.presets import resolve_scene
from hiem_envs.scenes.spec import SceneSpec
from hiem_envs.sim.bullet import RENDERERS, BulletScene, Camera

#: 40 px: SB3's NatureCNN (what MultiInputPolicy puts on ``rgb``) needs at least 36; 40 is a multiple of 8
#: (the perception network's strides) and splits into HIEM's 10 x 10 maps in whole 4 x 4 blocks
DEFAULT_RESOLUTION = 40
MIN_RESOLUTION = 8
#: bytes per pixel of a pose kept in the observation cache (rgb 3 + segmentation 1 + depth 4)
CACHED_BYTES_PER_PIXEL = 8
#: bytes per pixel of one render in flight (pybullet's rgba, depth and segmentation buffers, and our copies)
RENDER_BYTES_PER_PIXEL = 32
DEFAULT_SUCCESS_THRESHOLD = 0.05
AUTO_THRESHOLD_FRACTION = 0.6


def auto_thresholds(
    best_shares: np.ndarray, cap: float = DEFAULT_SUCCESS_THRESHOLD, fraction: float = AUTO_THRESHOLD_FRACTION
) -> np.ndarray:
    """Per-label share thresholds: ``min(cap, fraction x best share)``, ``cap`` for labels never seen.

    :param best_shares: the largest image share each label reaches in the scene, ``(N_LABELS,)``
    :param cap: the largest threshold
    :param fraction: share of each label's best share
    :return: float32 ``(N_LABELS,)``
    """
    best = np.asarray(best_shares, dtype=np.float32)
    return np.where(best > 0, np.minimum(cap, fraction * best), cap).astype(np.float32)


def observation_bytes(n_poses: int, resolution: int, cache: str = "memory") -> int:
    """Bytes an env's observations need: the per-pose cache (unless ``cache="none"``), one render, label shares.

    :param n_poses: free poses of the scene
    :param resolution: image side in pixels
    :param cache: ``"memory"``, ``"disk"`` or ``"none"``
    """
    pixels = resolution * resolution
    kept = n_poses * pixels * CACHED_BYTES_PER_PIXEL if cache != "none" else 0
    return kept + pixels * RENDER_BYTES_PER_PIXEL + n_poses * N_LABELS * 4


ObsType = dict[str, Any]


class ObjectSearchEnv(gym.Env[ObsType, np.int64]):
    """
    ## Description
    A robot on a pose grid (0.2 m cells, 4 headings) searches a procedurally generated indoor
    scene, built in pybullet, for an object named by its semantic label: the task of Ye and Yang,
    "Efficient Robotic Object Search via HIEM: Hierarchical Policy Learning with Intrinsic-Extrinsic
    Modeling". It sees the scene through
    an off-screen camera: RGB, semantic segmentation and metric depth. It has no map.

    ## Action Space
    ``Discrete(6)``: 0 move forward, 1 move backward, 2 move left, 3 move right (one cell,
    heading unchanged), 4 turn left, 5 turn right (90 degrees, cell unchanged). A move into a
    cell that is not free leaves the pose unchanged and sets ``info["collided"]``.

    ## Observation Space
    ``Dict``: ``rgb`` ``Box(0, 255, (H, W, 3), uint8)``; ``segmentation``
    ``Box(0, N_LABELS - 1, (H, W), uint8)``, the catalogue label of each pixel; ``depth``
    ``Box(0, max_depth, (H, W), float32)``, metres; ``target`` ``Discrete(N_LABELS)``.

    ## Rewards
    1 when the target's share of the image reaches the success threshold (the episode then
    terminates), 0 otherwise. Registered with ``max_episode_steps=500``.

    ## Starting State
    Without options the target is drawn from the scene's targets and the start pose from the
    free poses that are not goal poses of it; ``reset(options={"target": ..., "start_pose":
    (x, y, heading)})`` fixes them.

    ## Info
    ``pose``, ``target_name``, ``is_success``, ``collided``, ``shortest_path_length`` (from the
    current pose, in actions) and ``start_shortest_path_length`` (from the episode's start):
    privileged, for evaluation only.

    ## Arguments
    :param scene: ``"apartment"`` (default), ``"studio"``, ``"house"``, an int seed, a path to a scene JSON
        file or a ``SceneSpec``
    :param targets: labels that episodes may search for (default: the scene's targets)
    :param resolution: width and height of the images in pixels (40: SB3's NatureCNN needs at least 36)
    :param fov: field of view in degrees
    :param camera_height: camera height in metres
    :param max_depth: depth is clipped to this many metres
    :param renderer: ``"tiny"`` (TinyRenderer on the CPU) or ``"egl"`` (EGL plugin, needs a GPU)
    :param cache: ``"memory"`` (render each pose once, keep it), ``"disk"`` (also persist it, shared by
        processes and later runs), ``"none"``/``False`` (render every step)
    :param cache_dir: folder of the disk cache (default ``$HIEM_CACHE_DIR`` or ``~/.cache/hiem``)
    :param success_threshold: share of the image the target must fill: a float, a dict label -> float, or
        None (default): ``min(0.05, 0.6 * the largest share the label reaches in the scene)`` per label,
        which gives every target goal poses
    :param robot_radius: cells closer than this to an obstacle are not free, metres
    :param render_mode: ``None`` or ``"rgb_array"``
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scene: str | int | os.PathLike[str] | SceneSpec | dict[str, Any] = "apartment",
        targets: list[str] | tuple[str, ...] | None = None,
        resolution: int = DEFAULT_RESOLUTION,
        fov: float = 60.0,
        camera_height: float = 0.6,
        max_depth: float = 10.0,
        renderer: str = "tiny",
        cache: str | bool = "memory",
        cache_dir: str | os.PathLike[str] | None = None,
        success_threshold: float | dict[str, float] | None = None,
        robot_radius: float = ROBOT_RADIUS,
        render_mode: str | None = None,
    ) -> None:
        self._validate_args(resolution, renderer, cache, render_mode, fov, max_depth)
        self.cache_mode = "none" if cache is False else ("memory" if cache is True else str(cache))
        self.render_mode = render_mode
        self.spec_scene: SceneSpec = resolve_scene(scene)
        self.camera = Camera(
            resolution=int(resolution), fov=float(fov), height=float(camera_height), max_depth=float(max_depth)
        )
        self.renderer = renderer
        self.robot_radius = float(robot_radius)
        boxes = obstacle_boxes(self.spec_scene.objects, ROBOT_HEIGHT)
        self._clear = clearance_mask(boxes, self.spec_scene.size, self.robot_radius)
        free = largest_component(self._clear)  # pockets cut off by furniture are not poses
        if not free.any():
            raise ValueError("the scene has no free cell for the robot")
        self.grid = PoseGrid(free)
        # checked before the pybullet client and the cache exist, so a refusal leaves nothing behind
        n_poses = self.grid.n_poses
        check_memory(
            lambda resolution: observation_bytes(n_poses, resolution, self.cache_mode),
            {"resolution": int(resolution)},
            f"the observations of {n_poses:,} poses (cache={self.cache_mode!r})",
            minimums={"resolution": MIN_RESOLUTION},
        )
        self._world = self.grid.world_poses()
        self.sim = BulletScene(self.spec_scene, self.camera, renderer)
        self._visible = self.sim.in_view(self._world)  # per pose, the bodies worth drawing
        try:
            self.table = self._load_observations(cache_dir)
            self._setup_targets(targets, success_threshold)
        except Exception:
            self.sim.close()
            raise
        self.observation_space = spaces.Dict(
            {
                "rgb": spaces.Box(0, 255, (resolution, resolution, 3), np.uint8),
                "segmentation": spaces.Box(0, N_LABELS - 1, (resolution, resolution), np.uint8),
                "depth": spaces.Box(0.0, self.camera.max_depth, (resolution, resolution), np.float32),
                "target": spaces.Discrete(N_LABELS),
            }
        )
        self.action_space = spaces.Discrete(N_ACTIONS)
        self._next = self.grid.next_pose.tolist()
        self._poses = [self.grid.pose_of(i) for i in range(self.grid.n_poses)]
        self._pose = 0
        self._target = self.targets[0]
        self._dist: list[int] = self._dist_lists[self._target]
        self._start_dist = 0
        self._obs: ObsType | None = None

    # -- construction -------------------------------------------------------------------------
    @staticmethod
    def _validate_args(resolution: Any, renderer: Any, cache: Any, render_mode: Any, fov: Any, max_depth: Any) -> None:
        if isinstance(resolution, bool) or not isinstance(resolution, int | np.integer):
            raise TypeError(f"resolution must be an int, got {type(resolution).__name__}")
        if resolution < MIN_RESOLUTION:
            raise ValueError(f"resolution {resolution} is too small: at least {MIN_RESOLUTION} pixels")
        if renderer not in RENDERERS:
            raise ValueError(f"unknown renderer {renderer!r}; valid renderers: {', '.join(RENDERERS)}")
        if cache not in (True, False) and cache not in CACHE_MODES:
            raise ValueError(f"unknown cache {cache!r}; valid choices: {', '.join(CACHE_MODES)}, True, False")
        if render_mode is not None and render_mode not in ObjectSearchEnv.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; valid render modes: None, 'rgb_array'")
        if not 1.0 <= float(fov) < 180.0:
            raise ValueError(f"fov must be in [1, 180) degrees, got {fov}")
        if float(max_depth) <= 0.1:
            raise ValueError(f"max_depth must be > 0.1 m, got {max_depth}")

    def _render_pose(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x, y, yaw = self._world[index]
        return self.sim.render(float(x), float(y), float(yaw), self._visible[index])

    def _load_observations(self, cache_dir: str | os.PathLike[str] | None) -> ObservationTable:
        n, res = self.grid.n_poses, self.camera.resolution
        if self.cache_mode != "disk":
            return render_all(self._render_pose, n, res, keep_images=self.cache_mode == "memory")
        key = cache_key(
            scene=self.spec_scene.to_dict(),
            camera=self.camera,
            renderer=self.renderer,
            radius=self.robot_radius,
            version=__version__,
        )
        self.cache_path = Path(cache_dir or default_cache_dir()) / f"{self.spec_scene.name}-{key}.npz"
        table = load_table(self.cache_path, key, n, res)
        if table is None:
            table = render_all(self._render_pose, n, res, keep_images=True)
            save_table(self.cache_path, key, table)
        return table

    def _setup_targets(self, targets: Any, threshold: float | dict[str, float] | None) -> None:
        names = list(self.spec_scene.targets if targets is None else targets)
        if isinstance(targets, str):
            raise TypeError("targets must be a list of labels, not a string")
        if not names:
            raise ValueError("targets must not be empty")
        present = set(self.spec_scene.labels_present())
        ids = []
        for name in names:
            lab = label_id(name)
            if LABELS[lab] not in present:
                raise ValueError(
                    f"target {LABELS[lab]!r} is not in scene {self.spec_scene.name!r}; "
                    f"valid targets: {', '.join(sorted(present))}"
                )
            ids.append(lab)
        self.label_best_shares = self.table.areas.max(axis=0).astype(np.float32)
        self.label_thresholds = self._thresholds(threshold)
        self.thresholds = {lab: float(self.label_thresholds[lab]) for lab in ids}
        self.success_threshold = (
            DEFAULT_SUCCESS_THRESHOLD if threshold is None or isinstance(threshold, dict) else float(threshold)
        )
        self.targets: list[int] = ids
        self.goal_masks: dict[int, np.ndarray] = {}
        self.distances: dict[int, np.ndarray] = {}
        for lab in ids:
            goals = self.table.areas[:, lab] >= self.thresholds[lab]
            if not goals.any():
                best = float(self.table.areas[:, lab].max())
                raise ValueError(
                    f"target {LABELS[lab]!r} has no goal pose at success threshold "
                    f"{self.thresholds[lab]:.3f}: it covers at most {best:.3f} of the image; "
                    "lower success_threshold or choose another target"
                )
            self.goal_masks[lab] = goals
            self.distances[lab] = self.grid.distances_to(goals)
        self._dist_lists = {lab: d.tolist() for lab, d in self.distances.items()}
        self._starts = {lab: np.flatnonzero(d > 0) for lab, d in self.distances.items()}

    def _thresholds(self, threshold: float | dict[str, float] | None) -> np.ndarray:
        """Success threshold of every label, (N_LABELS,) float32."""
        auto = auto_thresholds(self.label_best_shares)
        if threshold is None:
            return auto
        if isinstance(threshold, dict):
            out = auto.copy()
            for k, v in threshold.items():
                out[label_id(k)] = v
        else:
            out = np.full(N_LABELS, threshold, dtype=np.float32)
        bad = [f"{LABELS[i]}={out[i]}" for i in range(N_LABELS) if not 0.0 < out[i] <= 1.0]
        if bad:
            raise ValueError(f"success thresholds must be in (0, 1]: {', '.join(bad)}")
        return out

    # -- episodes -----------------------------------------------------------------------------
    def _observation(self, index: int) -> ObsType:
        t = self.table
        if t.rgb is not None and t.segmentation is not None and t.depth is not None:
            return {
                "rgb": t.rgb[index].copy(),
                "segmentation": t.segmentation[index].copy(),
                "depth": t.depth[index].copy(),
                "target": self._target,
            }
        rgb, seg, depth = self._render_pose(index)
        return {"rgb": rgb, "segmentation": seg, "depth": depth, "target": self._target}

    def _resolve_start(self, target: int, start_pose: Any) -> int:
        if start_pose is None:
            starts = self._starts[target]
            if not starts.size:
                raise ValueError(f"every free pose is a goal pose of {LABELS[target]!r}")
            return int(starts[self.np_random.integers(starts.size)])
        try:
            x, y, h = (int(v) for v in start_pose)
        except (TypeError, ValueError):
            raise ValueError(f"start_pose must be (cell x, cell y, heading 0..3), got {start_pose!r}") from None
        index = self.grid.index_of(x, y, h)
        if index < 0 and 0 <= x < self._clear.shape[0] and 0 <= y < self._clear.shape[1] and self._clear[x, y]:
            raise ValueError(
                f"start_pose {start_pose!r} is unreachable: its cell is cut off from the rest of the scene"
            )
        if index < 0:
            nx, ny = self.grid.free.shape
            raise ValueError(
                f"start_pose {start_pose!r} is not a free pose: cells are 0..{nx - 1} x 0..{ny - 1}, "
                f"headings 0..{N_HEADINGS - 1}, and the cell must be free (see env.unwrapped.grid.free)"
            )
        d = self.distances[target][index]
        if d < 0:
            raise ValueError(f"start_pose {start_pose!r} cannot reach {LABELS[target]!r}")
        if d == 0:
            raise ValueError(f"start_pose {start_pose!r} is already a goal pose of {LABELS[target]!r}")
        return index

    def _resolve_target(self, target: Any) -> int:
        if target is None:
            return self.targets[int(self.np_random.integers(len(self.targets)))]
        lab = label_id(target)
        if lab not in self.targets:
            raise ValueError(
                f"target {LABELS[lab]!r} is not a target of this env; "
                f"valid targets: {', '.join(LABELS[t] for t in self.targets)}"
            )
        return lab

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsType, dict[str, Any]]:
        """Start an episode.

        :param seed: seeds ``self.np_random``
        :param options: ``{"target": label name or id, "start_pose": (x, y, heading)}``, both optional
        """
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"target", "start_pose"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; valid options: 'target', 'start_pose'")
        target = self._resolve_target(options.get("target"))
        start = self._resolve_start(target, options.get("start_pose"))
        # state changes only once every option has been accepted
        self._target, self._pose = target, start
        self._dist = self._dist_lists[target]
        self._start_dist = self._dist[start]
        self._obs = self._observation(start)
        return self._obs, self._info(False)

    def _info(self, collided: bool) -> dict[str, Any]:
        d = self._dist[self._pose]
        return {
            "pose": self._poses[self._pose],
            "target_name": LABELS[self._target],
            "is_success": d == 0,
            "collided": collided,
            "shortest_path_length": d,
            "start_shortest_path_length": self._start_dist,
        }

    def step(self, action: Any) -> tuple[ObsType, SupportsFloat, bool, bool, dict[str, Any]]:
        """Take one of the 6 actions.

        :param action: 0..5, see the class docstring
        """
        if type(action) is not int:
            try:
                action = operator.index(action)  # numpy integers, 0-d integer arrays
            except TypeError:
                action = self._check_action(action)
        if not 0 <= action < N_ACTIONS:
            action = self._check_action(action)
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        pose = self._pose
        nxt = self._next[pose][action]
        self._pose = nxt
        self._obs = self._observation(nxt)
        success = self._dist[nxt] == 0
        return self._obs, 1.0 if success else 0.0, success, False, self._info(nxt == pose and action < 4)

    @staticmethod
    def _check_action(action: Any) -> int:
        arr = np.asarray(action)
        if arr.size == 1 and np.issubdtype(arr.dtype, np.integer):
            a = int(arr.reshape(()))
            if 0 <= a < N_ACTIONS:
                return a
        valid = ", ".join(f"{i} {name}" for i, name in enumerate(ACTIONS))
        raise ValueError(f"invalid action {action!r}; valid actions: {valid}")

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        """The current RGB view (``render_mode="rgb_array"``), else None."""
        if self.render_mode != "rgb_array":
            return None
        if self._obs is None:
            return self._observation(self._pose)["rgb"]
        return self._obs["rgb"].copy()

    def close(self) -> None:
        """Release the pybullet client; safe to call twice."""
        self.sim.close()

    # -- privileged helpers (evaluation, pictures, the Oracle) ----------------------------------
    @property
    def pose(self) -> tuple[int, int, int]:
        """The current pose (cell x, cell y, heading)."""
        return self._poses[self._pose]

    @property
    def target(self) -> int:
        """The current target's label id."""
        return self._target

    def optimal_actions(self, pose: tuple[int, int, int] | None = None, target: str | int | None = None) -> list[int]:
        """Actions that shorten the path to the target by one (privileged: for the Oracle).

        :param pose: a pose (default: the current one)
        :param target: a target (default: the current one)
        """
        lab = self._target if target is None else self._resolve_target(target)
        index = self._pose if pose is None else self.grid.index_of(*pose)
        dist = self.distances[lab]
        return [a for a in range(N_ACTIONS) if dist[self.grid.next_pose[index, a]] == dist[index] - 1]

    def top_down_map(
        self,
        trajectory: list[tuple[int, int, int]] | None = None,
        subgoals: list[int] | None = None,
        scale: int = 60,
        *,
        agent: str | None = None,
        title: bool | str = True,
        legend: bool = True,
    ) -> np.ndarray:
        """A top-down picture (RGB uint8) of the scene and the current target's goal cells, with the robot or
        a trajectory (start and end marked); see :func:`hiem_envs.viz.render_map`.

        :param trajectory: poses visited, in order
        :param subgoals: the running sub-goal of each step (or pose) of ``trajectory``; each step takes its
            sub-goal's map colour
        :param scale: pixels per metre
        :param agent: who walked the path, first in the title
        :param title: True: scene, target, steps, shortest path and outcome; a string: that text; False: none
        :param legend: draw a legend of what is drawn
        """
        from hiem_envs.viz import env_picture

        return env_picture(self, trajectory, subgoals, scale, agent=agent, title=title, legend=legend).image
