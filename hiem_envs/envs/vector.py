"""ObjectSearch-v0 as one native vector env: N episodes over one shared scene build.

``gym.make_vec("ObjectSearch-v0", num_envs=N)`` (or ``vectorization_mode="vector_entry_point"``)
builds the scene, renders the pose table, runs the BFS and finds the goal poses once, and steps
all N episodes with array look-ups. Sub-env by sub-env it gives exactly what N
``gym.make("ObjectSearch-v0", ...)`` envs in a :class:`gymnasium.vector.SyncVectorEnv` give.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from hiem_envs.envs.object_search import DEFAULT_RESOLUTION, ObjectSearchEnv
from hiem_envs.grid import ACTIONS, N_ACTIONS
from hiem_envs.memory import check_memory
from hiem_envs.pooling import pooled_bytes, pooled_spaces, pooled_table
from hiem_envs.scenes.catalogue import LABELS, N_LABELS

#: Bytes each sub-env needs per pixel of its images at one time: the batch returned (rgb 3 +
#: segmentation 1 + depth 4), and a final observation of the same size (same-step autoreset).
_BYTES_PER_PIXEL = 2 * (3 + 1 + 4)
#: Per sub-env state (pose, target, counters, a random generator), bytes, rounded up.
_STATE_BYTES = 4096

_INFO_KEYS = ("pose", "target_name", "is_success", "collided", "shortest_path_length", "start_shortest_path_length")


class ObjectSearchVectorEnv(VectorEnv):
    """
    ## Description
    ``num_envs`` independent ObjectSearch-v0 episodes (see
    :class:`~hiem_envs.envs.object_search.ObjectSearchEnv`) in one scene. The sub-envs share one
    :class:`ObjectSearchEnv` (``self.env``): its scene build, observation table, pose
    transitions, BFS distances and goal masks. A step is array look-ups for all sub-envs at
    once; only sub-envs whose episode (re)starts run Python code of their own, to draw their
    target and start pose from their own random generator, in the order a single env does.

    Each sub-env gives bit for bit what ``gym.make("ObjectSearch-v0", **env_kwargs)`` gives with
    the same seeds, options and actions, including its ``TimeLimit`` truncation
    (``max_episode_steps``, 500 at registration).

    ## Autoreset
    ``autoreset_mode`` (one of Gymnasium's :class:`~gymnasium.vector.AutoresetMode`, also in
    ``metadata["autoreset_mode"]``):

    - ``"NextStep"`` (default, as :class:`~gymnasium.vector.SyncVectorEnv`): after a sub-env's
      episode ends, its next ``step`` ignores its action and resets it (reward 0, not
      terminated, not truncated, the reset's info).
    - ``"SameStep"``: a sub-env that ends is reset in the same ``step``; the returned
      observation and info are the new episode's, and ``info["final_obs"]`` (object array) /
      ``info["final_info"]`` (masked arrays) hold the last ones of the old episode.
    - ``"Disabled"``: the caller resets ended sub-envs with ``reset(options={"reset_mask": ...})``.

    ## Spaces, info, seeding
    The batched spaces of ``ObjectSearch-v0`` (``batch_space``): ``Dict`` of ``rgb`` ``(N, H, W, 3)``,
    ``segmentation`` ``(N, H, W)``, ``depth`` ``(N, H, W)``, ``target`` ``MultiDiscrete``; actions
    ``MultiDiscrete([6] * N)``. ``info`` is Gymnasium's vector convention: each key maps to an
    array over sub-envs (``pose`` and ``target_name`` as object arrays), with a boolean mask
    under ``"_" + key``. ``reset(seed=s)`` seeds sub-env ``i`` with ``s + i`` (or a list of
    seeds, one per sub-env). ``options`` take ``target`` and ``start_pose`` for all sub-envs, or
    per sub-env as a list of ``num_envs`` entries (``None`` = draw it), and ``reset_mask``.

    ## Pooled features (the fast path)
    ``pooled_resolution=r`` adds three observation keys, computed once per pose when the env is
    built (:mod:`hiem_envs.pooling`): ``pooled_segmentation`` (uint8 ``(r * r * N_LABELS,)``,
    per-label area share of each of ``r x r`` cells, channels last), ``pooled_depth`` (uint8
    ``(r * r,)``) and ``label_shares`` (float32 ``(N_LABELS,)``). They are functions of the
    ``segmentation`` and ``depth`` images only, exactly what HIEM computes from them
    (:func:`hiem_sb3.common.frames.make_frame` reads them when present); the four keys of the
    single env are unchanged.

    ## Arguments
    :param num_envs: number of sub-envs, >= 1
    :param max_episode_steps: truncate an episode after this many steps (None: never)
    :param autoreset_mode: ``"NextStep"``, ``"SameStep"`` or ``"Disabled"`` (or an ``AutoresetMode``)
    :param pooled_resolution: add the pooled-feature keys at this many cells per side (HIEM's
        ``resolution``, 10); None (default): off
    :param env_kwargs: the arguments of :class:`ObjectSearchEnv` (scene, resolution, cache, ...)
    """

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int | None = 500,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        pooled_resolution: int | None = None,
        **env_kwargs: Any,
    ) -> None:
        # every argument is checked before the scene is built
        self.num_envs = self._check_num_envs(num_envs)
        self.max_episode_steps = self._check_max_steps(max_episode_steps)
        self.autoreset_mode = self._check_autoreset_mode(autoreset_mode)
        bound = self._check_env_kwargs(env_kwargs)
        resolution = bound.arguments.get("resolution")
        self.pooled_resolution = self._check_pooled(pooled_resolution, resolution, bound.arguments.get("cache"))
        self._check_memory(self.num_envs, resolution, self.pooled_resolution)

        self.env = ObjectSearchEnv(**env_kwargs)
        env = self.env
        n = self.num_envs
        self.metadata = {**ObjectSearchEnv.metadata, "autoreset_mode": self.autoreset_mode}
        self.render_mode = env.render_mode
        self._pooled: dict[str, np.ndarray] = {}
        self.single_observation_space = env.observation_space
        if self.pooled_resolution is not None:
            t = env.table
            assert t.segmentation is not None and t.depth is not None
            r = self.pooled_resolution
            self._pooled = pooled_table(t.segmentation, t.depth, N_LABELS, r, env.camera.max_depth, t.areas)
            base = env.observation_space
            assert isinstance(base, spaces.Dict)
            self.single_observation_space = spaces.Dict({**base.spaces, **pooled_spaces(N_LABELS, r)})
        self.single_action_space = env.action_space
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(env.action_space, n)

        # shared look-up tables
        self._table = env.table
        self._next_pose = env.grid.next_pose.astype(np.int64)
        self._target_ids = np.asarray(env.targets, dtype=np.int64)
        self._slot_of = {lab: k for k, lab in enumerate(env.targets)}
        self._dist = np.stack([env.distances[lab] for lab in env.targets]).astype(np.int64)  # (targets, poses)
        self._starts = [np.flatnonzero(self._dist[k] > 0) for k in range(len(env.targets))]
        self._pose_objects = np.empty(env.grid.n_poses, dtype=object)
        self._pose_objects[:] = [env.grid.pose_of(i) for i in range(env.grid.n_poses)]
        self._label_names = np.asarray(LABELS, dtype=object)

        # per sub-env state
        self._rngs: list[np.random.Generator | None] = [None] * n
        self._rng_seeds: list[int | None] = [None] * n
        self._pose = np.zeros(n, dtype=np.int64)
        self._slot = np.zeros(n, dtype=np.int64)
        self._elapsed = np.zeros(n, dtype=np.int64)
        self._start_dist = np.zeros(n, dtype=np.int64)
        self._collided = np.zeros(n, dtype=bool)
        self._started = np.zeros(n, dtype=bool)
        self._autoreset_envs = np.zeros(n, dtype=bool)

    # -- argument checks ---------------------------------------------------------------------
    @staticmethod
    def _check_num_envs(num_envs: Any) -> int:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer):
            raise TypeError(f"num_envs must be an int >= 1, got {type(num_envs).__name__}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        return int(num_envs)

    @staticmethod
    def _check_max_steps(max_steps: Any) -> int | None:
        if max_steps is None:
            return None
        if isinstance(max_steps, bool) or not isinstance(max_steps, int | np.integer) or max_steps < 1:
            raise ValueError(f"max_episode_steps must be an int >= 1 or None, got {max_steps!r}")
        return int(max_steps)

    @staticmethod
    def _check_autoreset_mode(mode: Any) -> AutoresetMode:
        if isinstance(mode, AutoresetMode):
            return mode
        try:
            return AutoresetMode(mode)
        except ValueError:
            valid = ", ".join(repr(m.value) for m in AutoresetMode)
            raise ValueError(f"unknown autoreset_mode {mode!r}; valid modes: {valid}") from None

    @staticmethod
    def _check_env_kwargs(env_kwargs: dict[str, Any]) -> inspect.BoundArguments:
        signature = inspect.signature(ObjectSearchEnv.__init__)
        try:
            bound = signature.bind(None, **env_kwargs)
        except TypeError:
            valid = [p for p in signature.parameters if p != "self"]
            unknown = sorted(set(env_kwargs) - set(valid))
            raise TypeError(
                f"unknown ObjectSearch-v0 arguments {unknown}; valid arguments: {', '.join(valid)}, "
                "and for the vector env num_envs, max_episode_steps, autoreset_mode"
            ) from None
        bound.apply_defaults()
        return bound

    @staticmethod
    def _check_pooled(pooled: Any, resolution: Any, cache: Any) -> int | None:
        if pooled is None:
            return None
        if isinstance(pooled, bool) or not isinstance(pooled, int | np.integer) or pooled < 1:
            raise ValueError(f"pooled_resolution must be None or an int >= 1, got {pooled!r}")
        if isinstance(resolution, int | np.integer) and pooled > resolution:
            raise ValueError(f"pooled_resolution {pooled} is larger than the image resolution {resolution}")
        if cache in ("none", False):
            raise ValueError("pooled_resolution needs the observation table: cache='memory' or 'disk', not 'none'")
        return int(pooled)

    @staticmethod
    def memory_needed(num_envs: int, resolution: int = DEFAULT_RESOLUTION, pooled_resolution: int | None = None) -> int:
        """Bytes the per-sub-env part of a vector env needs (its observation batches and state).

        The shared part (one scene, one observation table) is the size of one env's.

        :param num_envs: number of sub-envs
        :param resolution: image side in pixels
        :param pooled_resolution: side of the pooled-feature maps (None: off)
        """
        per = _BYTES_PER_PIXEL * resolution * resolution + _STATE_BYTES
        if pooled_resolution is not None:
            per += 2 * pooled_bytes(N_LABELS, pooled_resolution)
        return num_envs * per

    @classmethod
    def _check_memory(cls, num_envs: int, resolution: Any, pooled: int | None) -> None:
        if isinstance(resolution, bool) or not isinstance(resolution, int | np.integer) or resolution < 1:
            resolution = DEFAULT_RESOLUTION  # the env reports a bad resolution itself
        res = int(resolution)
        check_memory(
            lambda num_envs: cls.memory_needed(num_envs, res, pooled),
            {"num_envs": num_envs},
            f"the observation batches of the sub-envs ({cls.memory_needed(1, res, pooled) / 2**10:.1f} KiB each "
            f"at resolution {res})",
        )

    # -- observations and infos --------------------------------------------------------------
    def _observations(self, poses: np.ndarray, slots: np.ndarray) -> dict[str, np.ndarray]:
        t = self._table
        if t.rgb is not None and t.segmentation is not None and t.depth is not None:
            rgb, seg, depth = t.rgb[poses], t.segmentation[poses], t.depth[poses]
        else:  # cache="none": render every sub-env's view (slow, as a single env is)
            views = [self.env._render_pose(int(p)) for p in poses]
            rgb = np.stack([v[0] for v in views])
            seg = np.stack([v[1] for v in views])
            depth = np.stack([v[2] for v in views])
        obs = {"rgb": rgb, "segmentation": seg, "depth": depth, "target": self._target_ids[slots]}
        for key, table in self._pooled.items():
            obs[key] = table[poses]
        return obs

    def _infos(self) -> dict[str, Any]:
        d = self._dist[self._slot, self._pose]
        info: dict[str, Any] = {
            "pose": self._pose_objects[self._pose],
            "target_name": self._label_names[self._target_ids[self._slot]],
            "is_success": d == 0,
            "collided": self._collided.copy(),
            "shortest_path_length": d,
            "start_shortest_path_length": self._start_dist.copy(),
        }
        everyone = np.ones(self.num_envs, dtype=bool)
        for key in _INFO_KEYS:
            info[f"_{key}"] = everyone.copy()
        return info

    @staticmethod
    def _masked(info: dict[str, Any], mask: np.ndarray) -> dict[str, Any]:
        """Infos of the sub-envs in ``mask`` only, as ``SyncVectorEnv`` gathers them (0/None elsewhere)."""
        out: dict[str, Any] = {}
        for key in _INFO_KEYS:
            value = info[key]
            if value.dtype == object:
                arr = np.full(len(mask), None, dtype=object)
                arr[mask] = value[mask]
            else:
                arr = np.where(mask, value, np.zeros((), dtype=value.dtype))
            out[key], out[f"_{key}"] = arr, mask.copy()
        return out

    # -- reset ----------------------------------------------------------------------------------
    def _per_env_options(self, options: dict[str, Any]) -> list[dict[str, Any]]:
        """Split reset options into one dict per sub-env (``target``/``start_pose`` may be lists)."""
        unknown = set(options) - {"target", "start_pose"}
        if unknown:
            raise ValueError(
                f"unknown reset options {sorted(unknown)}; valid options: 'target', 'start_pose', 'reset_mask'"
            )
        n = self.num_envs
        per: list[dict[str, Any]] = [{} for _ in range(n)]
        target = options.get("target")
        if isinstance(target, list | tuple | np.ndarray):
            if len(target) != n:
                raise ValueError(f"options['target'] as a list needs one entry per sub-env ({n}), got {len(target)}")
            for i, t in enumerate(target):
                per[i]["target"] = None if t is None else (int(t) if isinstance(t, np.integer) else t)
        elif target is not None:
            for p in per:
                p["target"] = target
        pose = options.get("start_pose")
        nested = isinstance(pose, list | tuple | np.ndarray) and any(
            p is None or isinstance(p, list | tuple | np.ndarray) for p in pose
        )
        if nested:
            assert pose is not None
            if len(pose) != n:
                raise ValueError(
                    f"options['start_pose'] as a list of poses needs one entry per sub-env ({n}), got {len(pose)}"
                )
            for i, sp in enumerate(pose):
                per[i]["start_pose"] = sp
        elif pose is not None:
            for p in per:
                p["start_pose"] = pose
        return per

    def _seeds(self, seed: int | Sequence[int | None] | None) -> list[int | None]:
        if seed is None:
            return [None] * self.num_envs
        if isinstance(seed, bool):
            raise TypeError("seed must be None, an int or a list of one seed per sub-env, got a bool")
        if isinstance(seed, int | np.integer):
            return [int(seed) + i for i in range(self.num_envs)]
        seeds = list(seed)
        if len(seeds) != self.num_envs:
            raise ValueError(
                f"If seeds are passed as a list the length must match num_envs={self.num_envs} "
                f"but got length={len(seeds)}."
            )
        return seeds

    def _rng(self, i: int) -> np.random.Generator:
        rng = self._rngs[i]
        if rng is None:  # like gym.Env.np_random: a random seed on first use
            rng, self._rng_seeds[i] = seeding.np_random()
            self._rngs[i] = rng
        return rng

    def _draw(self, rng: np.random.Generator, target: Any, start_pose: Any) -> tuple[int, int]:
        """(target slot, start pose) of a new episode: draws what ``options`` leave open, in the
        single env's order (target, then start pose), from ``rng``."""
        env = self.env
        if target is None:
            slot = int(rng.integers(len(self._target_ids)))
        else:
            lab = env._resolve_target(target)
            slot = self._slot_of[lab]
        if start_pose is None:
            starts = self._starts[slot]
            if not starts.size:
                raise ValueError(f"every free pose is a goal pose of {LABELS[self._target_ids[slot]]!r}")
            return slot, int(starts[rng.integers(starts.size)])
        return slot, env._resolve_start(int(self._target_ids[slot]), start_pose)

    def _restart(self, index: np.ndarray) -> None:
        """Autoreset: new episodes (no seed, no options) for the sub-envs in ``index``."""
        for i in index.tolist():
            slot, pose = self._draw(self._rng(i), None, None)
            self._slot[i], self._pose[i] = slot, pose
        self._start_dist[index] = self._dist[self._slot[index], self._pose[index]]
        self._elapsed[index] = 0
        self._collided[index] = False
        self._autoreset_envs[index] = False

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Reset every sub-env (or those in ``options["reset_mask"]``).

        :param seed: None, an int (sub-env ``i`` gets ``seed + i``) or one seed per sub-env
        :param options: ``target`` and ``start_pose`` (one for all, or lists of one per sub-env),
            ``reset_mask`` (bool array ``(num_envs,)``: reset only these)
        """
        n = self.num_envs
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if mask is not None:
            if not isinstance(mask, np.ndarray):
                raise TypeError(f"`options['reset_mask']` must be a numpy array, got {type(mask)}")
            if mask.shape != (n,):
                raise ValueError(f"`options['reset_mask']` must have shape `({n},)`, got {mask.shape}")
            if mask.dtype != np.bool_:
                raise TypeError(f"`options['reset_mask']` must have `dtype=np.bool_`, got {mask.dtype}")
            if not mask.any():
                raise ValueError(
                    "`options['reset_mask']` must contain a boolean array with at least one True value, "
                    f"got reset_mask={mask}"
                )
        seeds = self._seeds(seed)
        per = self._per_env_options(options)
        todo = np.flatnonzero(mask) if mask is not None else np.arange(n)
        # resolve every sub-env first, on copies of the generators: a bad option changes nothing
        new: dict[int, tuple[np.random.Generator, int | None, int, int]] = {}
        for i in todo.tolist():
            rng_seed: int | None
            if seeds[i] is not None:
                rng, rng_seed = seeding.np_random(seeds[i])
            elif self._rngs[i] is not None:
                old = self._rngs[i]
                assert old is not None
                rng, rng_seed = np.random.Generator(type(old.bit_generator)()), self._rng_seeds[i]
                rng.bit_generator.state = old.bit_generator.state
            else:
                rng, rng_seed = seeding.np_random()
            slot, pose = self._draw(rng, per[i].get("target"), per[i].get("start_pose"))
            new[i] = (rng, rng_seed, slot, pose)
        for i, (rng, rng_seed, slot, pose) in new.items():
            self._rngs[i], self._rng_seeds[i] = rng, rng_seed
            self._slot[i], self._pose[i] = slot, pose
        self._start_dist[todo] = self._dist[self._slot[todo], self._pose[todo]]
        self._elapsed[todo] = 0
        self._collided[todo] = False
        self._autoreset_envs[todo] = False
        self._started[todo] = True
        obs = self._observations(self._pose, self._slot)
        info = self._infos()
        if mask is not None:
            info = self._masked(info, mask)
        return obs, info

    # -- step -----------------------------------------------------------------------------------
    def _check_actions(self, actions: Any) -> np.ndarray:
        arr = np.asarray(actions)
        ok = np.issubdtype(arr.dtype, np.integer) and arr.shape == (self.num_envs,)
        if not ok or (arr.size and (arr.min() < 0 or arr.max() >= N_ACTIONS)):
            valid = ", ".join(f"{i} {name}" for i, name in enumerate(ACTIONS))
            raise ValueError(
                f"invalid actions {actions!r}: need {self.num_envs} integer actions in 0..{N_ACTIONS - 1} "
                f"(shape ({self.num_envs},)); valid actions: {valid}"
            )
        return arr.astype(np.int64, copy=False)

    def step(self, actions: Any) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every sub-env (see the class docstring for what happens at episode ends).

        :param actions: ``(num_envs,)`` integer actions 0..5
        """
        acts = self._check_actions(actions)
        if not self._started.all():
            raise RuntimeError(
                f"call reset() before step(): sub-envs {np.flatnonzero(~self._started).tolist()} were never reset"
            )
        mode = self.autoreset_mode
        if mode == AutoresetMode.DISABLED and self._autoreset_envs.any():
            raise RuntimeError(
                f"sub-envs {np.flatnonzero(self._autoreset_envs).tolist()} ended; with autoreset_mode "
                "'Disabled' reset them with reset(options={'reset_mask': ...}) before stepping"
            )
        restart = self._autoreset_envs.copy() if mode == AutoresetMode.NEXT_STEP else np.zeros(self.num_envs, bool)
        stepping = ~restart
        old = self._pose
        nxt = self._next_pose[old, acts]
        self._pose = np.where(stepping, nxt, old)
        self._collided = stepping & (nxt == old) & (acts < 4)
        self._elapsed += stepping
        terminated = stepping & (self._dist[self._slot, self._pose] == 0)
        truncated = stepping & (
            self._elapsed >= self.max_episode_steps if self.max_episode_steps is not None else False
        )
        if restart.any():
            self._restart(np.flatnonzero(restart))
        ended = terminated | truncated
        rewards = terminated.astype(np.float64)
        final: dict[str, Any] = {}
        if mode == AutoresetMode.SAME_STEP and ended.any():
            final = self._final(ended)
            self._restart(np.flatnonzero(ended))
        else:
            self._autoreset_envs = ended
        obs = self._observations(self._pose, self._slot)
        info = self._infos()
        if final:
            info = {**final, **info}
        return obs, rewards, terminated, truncated, info

    def _final(self, ended: np.ndarray) -> dict[str, Any]:
        """``final_obs`` and ``final_info`` of the sub-envs whose episode ends (same-step autoreset)."""
        index = np.flatnonzero(ended)
        last = self._observations(self._pose[index], self._slot[index])
        final_obs = np.full(self.num_envs, None, dtype=object)
        for k, i in enumerate(index.tolist()):
            final_obs[i] = {key: value[k] for key, value in last.items()}
            final_obs[i]["target"] = int(last["target"][k])
        return {
            "final_obs": final_obs,
            "_final_obs": ended.copy(),
            "final_info": self._masked(self._infos(), ended),
            "_final_info": ended.copy(),
        }

    # -- the rest of the VectorEnv API ------------------------------------------------------------
    def render(self) -> tuple[np.ndarray, ...] | None:
        """The RGB view of every sub-env (``render_mode="rgb_array"``), else None."""
        if self.render_mode != "rgb_array":
            return None
        rgb = self._observations(self._pose, self._slot)["rgb"]
        return tuple(rgb[i] for i in range(self.num_envs))

    def close_extras(self, **kwargs: Any) -> None:
        """Release the shared pybullet client.

        :param kwargs: unused (Gymnasium's signature)
        """
        self.env.close()

    @property  # type: ignore[misc]
    def np_random(self) -> tuple[np.random.Generator, ...]:  # type: ignore[override]
        """The random generator of every sub-env (created with a random seed where unset)."""
        return tuple(self._rng(i) for i in range(self.num_envs))

    @property  # type: ignore[misc]
    def np_random_seed(self) -> tuple[int | None, ...]:  # type: ignore[override]
        """The seed of every sub-env's generator."""
        self.np_random  # noqa: B018 - creates the unset ones
        return tuple(self._rng_seeds)

    #: the per sub-env arrays of :meth:`get_state` (observations and infos are functions of them)
    _STATE_ARRAYS = ("_pose", "_slot", "_elapsed", "_start_dist", "_collided", "_started", "_autoreset_envs")

    def get_state(self) -> dict[str, Any]:
        """Every sub-env's running episode and random generator, as plain data (for checkpoints).

        :meth:`set_state` puts them back, so that the following steps and resets are the ones that
        would have followed here.
        """
        state: dict[str, Any] = {k: getattr(self, k).copy() for k in self._STATE_ARRAYS}
        state["rngs"] = [None if r is None else r.bit_generator.state for r in self._rngs]
        state["rng_seeds"] = list(self._rng_seeds)
        return state

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`get_state` of a vector env of the same scene and ``num_envs``.

        :param state: from :meth:`get_state`
        """
        if len(state["rngs"]) != self.num_envs:
            raise ValueError(f"the state is of {len(state['rngs'])} sub-envs, this vector env has {self.num_envs}")
        for key in self._STATE_ARRAYS:
            getattr(self, key)[:] = state[key]
        rngs: list[np.random.Generator | None] = []
        for saved in state["rngs"]:
            if saved is None:
                rngs.append(None)
                continue
            rng = np.random.Generator(getattr(np.random, saved["bit_generator"])())
            rng.bit_generator.state = saved
            rngs.append(rng)
        self._rngs, self._rng_seeds = rngs, list(state["rng_seeds"])

    @property
    def poses(self) -> list[tuple[int, int, int]]:
        """Every sub-env's pose (cell x, cell y, heading); privileged, for evaluation."""
        return list(self._pose_objects[self._pose])

    @property
    def targets_now(self) -> np.ndarray:
        """Every sub-env's current target label id."""
        return self._target_ids[self._slot].copy()

    @contextmanager
    def sub_env(self, index: int) -> Iterator[ObjectSearchEnv]:
        """The shared :class:`ObjectSearchEnv` as sub-env ``index`` sees it, inside the block.

        Its episode state (pose, target, distances) is that sub-env's, so ``pose``, ``target``,
        ``optimal_actions()``, ``top_down_map()`` and ``render()`` answer for it; it is put back
        afterwards. Read-only: stepping it does not step the sub-env.

        :param index: sub-env index, ``0 <= index < num_envs``
        """
        if not 0 <= index < self.num_envs:
            raise IndexError(f"sub-env index {index} out of range 0..{self.num_envs - 1}")
        env = self.env
        saved = (env._pose, env._target, env._dist, env._start_dist, env._obs)
        lab = int(self._target_ids[self._slot[index]])
        env._pose, env._target, env._dist = int(self._pose[index]), lab, env._dist_lists[lab]
        env._start_dist, env._obs = int(self._start_dist[index]), None
        try:
            yield env
        finally:
            env._pose, env._target, env._dist, env._start_dist, env._obs = saved

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """An attribute of every sub-env, as ``SyncVectorEnv.get_attr`` gives it.

        ``np_random`` and ``np_random_seed`` are the sub-envs' own; every other attribute is read
        off the shared :class:`ObjectSearchEnv` as each sub-env sees it (:meth:`sub_env`).

        :param name: attribute name
        """
        if name == "np_random":
            return self.np_random
        if name == "np_random_seed":
            return self.np_random_seed
        out = []
        for i in range(self.num_envs):
            with self.sub_env(i) as env:
                out.append(getattr(env, name))
        return tuple(out)

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """Call a method of every sub-env (on the shared env as it sees it, see :meth:`sub_env`).

        :param name: method name
        :param args: positional arguments
        :param kwargs: keyword arguments
        """
        out = []
        for i in range(self.num_envs):
            with self.sub_env(i) as env:
                attr = getattr(env, name)
                out.append(attr(*args, **kwargs) if callable(attr) else attr)
        return tuple(out)

    def __repr__(self) -> str:
        return f"ObjectSearchVectorEnv({self.env.spec_scene.name}, num_envs={self.num_envs})"


__all__ = ["ObjectSearchVectorEnv"]
