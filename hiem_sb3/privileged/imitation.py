"""DAgger into the learned parts of the agents, with privileged teachers: imitation ceilings (issue 18).

**Privileged, for diagnostics only; never used by an RL row.** The teachers read the env's true
pose, its BFS distances and the decomposed oracles' tables (:mod:`hiem_sb3.privileged.oracles`); the
learner reads only the agents' own inputs. The question answered: how well can each learned
part act on those inputs when it is taught directly, instead of learning from reward?

**What the learner sees.** Every agent here (HIEM, OptionCritic, DQN and A2C on
:class:`~hiem_sb3.HIEMTrunkExtractor`) turns an observation into the same frame (per-label area
shares of the segmentation and mean depth on 10 x 10 cells, uint8:
:func:`~hiem_sb3.common.frames.make_frame`) and sees the last 4 frames, an episode's first frame
filling the history. A frame depends on the pose's image only, so :class:`FrameTable` runs
``make_frame`` once on every pose's observation in the env's table, and a labelled state is kept
as the pose indices of its 4 frames (16 bytes instead of 16 kB). The pose index is a storage key,
never an input: :meth:`FrameTable.tensors` gives the arrays the DQN's features extractor and
HIEM's hierarchy state hold for the same observations (``tests/test_imitation.py`` pins it).

**Parts** (:data:`IMITATION_PARTS`), each trained in the real model class, so that
:func:`hiem_sb3.evaluate` runs the agent's own code on the result:

- ``"flat"``: SB3 DQN's Q network (HIEM's trunk and a linear head, the DQN row's network);
  teacher: the Oracle's actions (every action that shortens the BFS path to the target by one);
  roll-ins are batched over many episodes at once (:class:`FlatPart`).
- ``"high"``: HIEM's Q_h^e over the valid sub-goals, over the oracle low; teacher: the greedy
  oracle high of :class:`~hiem_sb3.privileged.oracles.DecomposedPolicy` (no switching).
- ``"proxy"``: HIEM's proxy Q_l^i, under the oracle high; teacher: every action on a shortest path
  to the sub-goal's reached poses (the proxy does not see the target).
- ``"low"``: HIEM's extrinsic Q_l^e, under the oracle high; teacher: the oracle low's actions
  (a shortest path to the sub-goal, arriving closest to the target).

The hierarchical roll-ins are :class:`DAggerHierarchy`, a ``DecomposedPolicy`` that records and
mixes in the teacher, so they follow the option rules the evaluation follows.

**Training.** The Q values are trained as logits of the teacher's choice: the loss is
``-log sum_{a in teacher's set} softmax(q)_a``, the softmax over the learner's valid choices
(:func:`teacher_nll`), so the network's greedy action is one the teacher would take.

**DAgger** (Ross, Gordon and Bagnell 2011, https://arxiv.org/abs/1011.0686): iteration ``i``
rolls in with the teacher with probability ``beta = beta_decay ** i`` at each decision (iteration
0: the teacher only) and with the learner otherwise (epsilon-greedy, as it is evaluated), labels
every visited state with the teacher's choice, adds them to everything collected so far and
retrains on the whole (:func:`dagger`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from torch import nn

from hiem_sb3.common.buffers import unit_float
from hiem_sb3.common.evaluation import Episode, evaluate
from hiem_sb3.common.extractors import HIEMTrunkExtractor
from hiem_sb3.common.frames import make_frame, max_depth_of
from hiem_sb3.privileged.oracles import DecomposedPolicy

#: the learned parts DAgger can train, in the order the benchmark runs them
IMITATION_PARTS = ("flat", "high", "proxy", "low")
#: hierarchical part -> (high level, low level) of the DecomposedPolicy that rolls it in and evaluates it
HIERARCHY_LEVELS = {"high": ("learned", "oracle"), "proxy": ("oracle", "proxy"), "low": ("oracle", "extrinsic")}


def check_parts(parts: Sequence[str]) -> tuple[str, ...]:
    """Validate part names (a clear error naming the valid ones).

    :param parts: names from :data:`IMITATION_PARTS`
    :return: the parts, duplicates removed, in the given order
    """
    unknown = [p for p in parts if p not in IMITATION_PARTS]
    if unknown or not parts:
        raise ValueError(f"unknown parts {unknown or list(parts)}; valid parts: {', '.join(IMITATION_PARTS)}")
    return tuple(dict.fromkeys(parts))


def _object_search(env: gym.Env) -> Any:
    u = env.unwrapped
    for name in ("grid", "table", "distances"):
        if not hasattr(u, name):
            raise TypeError(f"imitation needs an ObjectSearch-v0 env (its unwrapped env has no {name!r})")
    return u


# ----------------------------------------------------------------------------- the learner's inputs
class FrameTable:
    """The agents' input frame at every pose: :func:`~hiem_sb3.common.frames.make_frame` (the
    agents' own frame code) on each pose's segmentation and depth from the env's observation table.

    :param env: an ObjectSearch-v0 env (wrapped or not) with an observation cache
        (``cache="memory"`` or ``"disk"``)
    :param resolution: side of the pooled maps (10, the agents')
    :param chunk: poses converted at a time (bounds the temporary arrays)
    """

    def __init__(self, env: gym.Env, resolution: int = 10, chunk: int = 512) -> None:
        u = _object_search(env)
        table = u.table
        if table.segmentation is None or table.depth is None:
            raise TypeError("FrameTable needs the env's observation table: make the env with cache='memory' or 'disk'")
        space = u.observation_space
        self.n_labels = int(space["target"].n)
        self.resolution = int(resolution)
        n, r, labels = int(table.segmentation.shape[0]), self.resolution, self.n_labels
        self.seg = np.empty((n, r, r, labels), dtype=np.uint8)
        self.depth = np.empty((n, r, r), dtype=np.uint8)
        self.visible = np.empty((n, labels), dtype=bool)
        max_depth = max_depth_of(space)
        for lo in range(0, n, chunk):
            hi = min(lo + chunk, n)
            obs = {
                "segmentation": table.segmentation[lo:hi],
                "depth": table.depth[lo:hi],
                "target": np.zeros(hi - lo, dtype=np.int64),
            }
            frame, shares = make_frame(obs, labels, r, max_depth)
            self.seg[lo:hi], self.depth[lo:hi], self.visible[lo:hi] = frame.seg, frame.depth, shares > 0

    def tensors(self, poses: np.ndarray, device: th.device | str = "cpu") -> tuple[th.Tensor, th.Tensor]:
        """The stacked inputs of frame histories, as the networks get them.

        :param poses: pose index of each frame, ``(B, T)``, oldest first
        :param device: torch device
        :return: seg ``(B, T, r, r, L)`` and depth ``(B, T, r, r)``, float in [0, 1]
        """
        poses = np.asarray(poses, dtype=np.int64)
        return unit_float(self.seg[poses], device), unit_float(self.depth[poses], device)


def push_history(history: np.ndarray, poses: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Roll frame histories by one pose; where an episode starts, its first pose fills the history
    (as :func:`~hiem_sb3.common.frames.push_frame` and ``FrameStackObservation(padding_type="reset")`` do).

    :param history: ``(n, T)`` pose indices, oldest first
    :param poses: ``(n,)`` the new poses
    :param starts: ``(n,)`` bool, histories whose episode starts at ``poses``
    :return: the new ``(n, T)`` histories (the inputs are not modified)
    """
    out = np.concatenate([history[:, 1:], np.asarray(poses)[:, None]], axis=1)
    out[starts] = np.asarray(poses)[starts, None]
    return out


# ----------------------------------------------------------------------------- labelled states
@dataclass
class LabelledStates:
    """States labelled by a teacher: what DAgger aggregates.

    :param poses: ``(N, T)`` int32 pose index of each frame of the state's history (a key into
        :class:`FrameTable`; never an input)
    :param targets: ``(N,)`` int64 target label id
    :param labels: ``(N, C)`` bool, the teacher's choices (actions or sub-goals)
    :param valid: ``(N, C)`` bool, the choices open to the learner (a superset of ``labels``)
    :param subgoals: ``(N,)`` int64 running sub-goal index (low levels), -1 where none
    """

    poses: np.ndarray
    targets: np.ndarray
    labels: np.ndarray
    valid: np.ndarray
    subgoals: np.ndarray

    @classmethod
    def empty(cls, history: int, n_choices: int) -> LabelledStates:
        """No states.

        :param history: frames per state
        :param n_choices: actions or sub-goals
        """
        return cls(
            np.zeros((0, history), dtype=np.int32),
            np.zeros(0, dtype=np.int64),
            np.zeros((0, n_choices), dtype=bool),
            np.zeros((0, n_choices), dtype=bool),
            np.zeros(0, dtype=np.int64),
        )

    def __len__(self) -> int:
        return len(self.targets)

    def __add__(self, other: LabelledStates) -> LabelledStates:
        return LabelledStates(
            *(np.concatenate([a, b]) for a, b in zip(self.fields(), other.fields(), strict=True))  # type: ignore[arg-type]
        )

    def fields(self) -> tuple[np.ndarray, ...]:
        """The arrays, in the constructor's order."""
        return self.poses, self.targets, self.labels, self.valid, self.subgoals


class _StateLog:
    """Rows of labelled states appended one step at a time (one row or a batch of rows)."""

    def __init__(self) -> None:
        self.rows: list[tuple[np.ndarray, ...]] = []
        self.count = 0

    def add(self, poses: np.ndarray, targets: Any, labels: np.ndarray, valid: np.ndarray, subgoals: Any) -> None:
        poses = np.asarray(poses, dtype=np.int32).reshape(-1, np.shape(poses)[-1])
        n = len(poses)
        self.rows.append(
            (
                poses,
                np.broadcast_to(np.asarray(targets, dtype=np.int64), (n,)).copy(),
                np.asarray(labels, dtype=bool).reshape(n, -1),
                np.asarray(valid, dtype=bool).reshape(n, -1),
                np.broadcast_to(np.asarray(subgoals, dtype=np.int64), (n,)).copy(),
            )
        )
        self.count += n

    def build(self, history: int, n_choices: int) -> LabelledStates:
        if not self.rows:
            return LabelledStates.empty(history, n_choices)
        return LabelledStates(*(np.concatenate(col) for col in zip(*self.rows, strict=True)))


# ----------------------------------------------------------------------------- training
def teacher_nll(logits: th.Tensor, labels: th.Tensor, valid: th.Tensor) -> th.Tensor:
    """Mean negative log-probability of the teacher's set: ``-log sum_{a in labels} softmax(logits)_a``,
    the softmax over the valid choices.

    :param logits: ``(B, C)`` the network's Q values
    :param labels: ``(B, C)`` bool, the teacher's choices (at least one per row, all valid)
    :param valid: ``(B, C)`` bool, the learner's valid choices
    """
    every = th.logsumexp(logits.masked_fill(~valid, float("-inf")), dim=1)
    taught = th.logsumexp(logits.masked_fill(~labels, float("-inf")), dim=1)
    return (every - taught).mean()


class ImitationPart:
    """A learned part as DAgger sees it: roll-ins that label states, and the network's logits.

    Subclasses set ``name``, ``history``, ``n_choices`` and ``table`` and implement the four methods.
    """

    name: str
    history: int
    n_choices: int
    table: FrameTable
    device: th.device | str = "cpu"

    def collect(self, n_states: int, beta: float, rng: np.random.Generator) -> tuple[LabelledStates, dict[str, Any]]:
        """Roll in and label at least ``n_states`` states.

        :param n_states: states to label
        :param beta: probability that the teacher, not the learner, acts at a decision
        :param rng: generator of the mixture and of the teacher's ties
        :return: the states and statistics of the roll-ins (``rollin_success_rate``, ...)
        """
        raise NotImplementedError

    def logits(self, data: LabelledStates, index: np.ndarray) -> th.Tensor:
        """The network's Q values ``(B, C)`` on states ``index`` of ``data``, with gradients.

        :param data: labelled states
        :param index: rows of ``data``
        """
        raise NotImplementedError

    def parameters(self) -> list[nn.Parameter]:
        """The trained parameters."""
        raise NotImplementedError

    def sync(self) -> None:
        """Copy the trained network into its target network (what a saved model carries)."""
        raise NotImplementedError


def fit(
    part: ImitationPart,
    data: LabelledStates,
    epochs: float = 4.0,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
    optimizer: th.optim.Optimizer | None = None,
    rng: np.random.Generator | None = None,
) -> dict[str, float]:
    """Train ``part`` on ``data`` with :func:`teacher_nll` (Adam, shuffled minibatches).

    :param part: the part
    :param data: labelled states
    :param epochs: passes over ``data`` (a fraction trains on a random share of it)
    :param batch_size: states per gradient step
    :param learning_rate: Adam's step size (when ``optimizer`` is None)
    :param optimizer: an optimiser of ``part.parameters()`` to continue with (DAgger keeps one)
    :param rng: generator of the shuffling
    :return: ``loss`` and ``accuracy`` (greedy choice in the teacher's set) over the last pass,
        ``steps`` and ``seconds``
    """
    if len(data) == 0:
        raise ValueError("no labelled states to fit")
    rng = rng or np.random.default_rng()
    opt = optimizer or th.optim.Adam(part.parameters(), lr=learning_rate)
    n = len(data)
    n_steps = max(1, int(np.ceil(epochs * n / batch_size)))
    last = max(1, int(np.ceil(n / batch_size)))  # the statistics cover the last pass
    labels, valid = th.as_tensor(data.labels), th.as_tensor(data.valid)
    order = np.zeros(0, dtype=np.int64)
    losses, hits, seen = 0.0, 0, 0
    start = time.perf_counter()
    for step in range(n_steps):
        if len(order) < batch_size:
            order = np.concatenate([order, rng.permutation(n)])
        index, order = order[:batch_size], order[batch_size:]
        logits = part.logits(data, index)
        loss = teacher_nll(logits, labels[index], valid[index])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step >= n_steps - last:
            with th.no_grad():
                greedy = logits.masked_fill(~valid[index], float("-inf")).argmax(dim=1)
                hits += int(labels[index].gather(1, greedy[:, None]).sum())
            losses += float(loss.detach()) * len(index)
            seen += len(index)
    part.sync()
    return {"loss": losses / seen, "accuracy": hits / seen, "steps": n_steps, "seconds": time.perf_counter() - start}


def dagger(
    part: ImitationPart,
    iterations: int = 4,
    states: int = 240_000,
    beta_decay: float = 0.5,
    epochs: float = 4.0,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
    seed: int = 0,
    verbose: int = 1,
) -> tuple[LabelledStates, list[dict[str, Any]]]:
    """DAgger: roll in, label with the teacher, aggregate, retrain (see the module docstring).

    :param part: the learned part and its teacher
    :param iterations: roll-in / retrain rounds (the first one behaviour cloning: beta 1)
    :param states: labelled states in all, ``states // iterations`` a round
    :param beta_decay: beta of round ``i`` is ``beta_decay ** i``
    :param epochs: passes over the aggregate after each round
    :param batch_size: states per gradient step
    :param learning_rate: Adam's step size (one optimiser for all rounds)
    :param seed: seed of the mixture, the shuffling and the teacher's ties
    :param verbose: 1 prints a line per round
    :return: the aggregate and one dict per round (beta, roll-in statistics, fit statistics)
    """
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"iterations must be an int >= 1, got {iterations!r}")
    if isinstance(states, bool) or not isinstance(states, int) or states < iterations:
        raise ValueError(f"states must be an int >= iterations ({iterations}), got {states!r}")
    if not 0.0 <= beta_decay <= 1.0:
        raise ValueError(f"beta_decay must be in [0, 1], got {beta_decay}")
    rng = np.random.default_rng(seed)
    th.manual_seed(seed)
    optimizer = th.optim.Adam(part.parameters(), lr=learning_rate)
    data = LabelledStates.empty(part.history, part.n_choices)
    rounds = []
    for i in range(iterations):
        beta = beta_decay**i
        start = time.perf_counter()
        new, rollin = part.collect(states // iterations, beta, rng)
        collect_seconds = time.perf_counter() - start
        data = data + new
        fitted = fit(part, data, epochs, batch_size, learning_rate, optimizer, rng)
        rounds.append(
            {
                "iteration": i,
                "beta": beta,
                "new_states": len(new),
                "states": len(data),
                "collect_seconds": collect_seconds,
                **rollin,
                **{f"fit_{k}": v for k, v in fitted.items()},
            }
        )
        if verbose:
            print(
                f"  {part.name} round {i}: beta {beta:.3f}, {len(new)} new states ({len(data)} in all), "
                f"roll-in SR {rollin.get('rollin_success_rate', float('nan')):.2f}, "
                f"fit loss {fitted['loss']:.3f} accuracy {fitted['accuracy']:.3f} "
                f"({collect_seconds:.0f} s roll-in, {fitted['seconds']:.0f} s fit)",
                flush=True,
            )
    return data, rounds


# ----------------------------------------------------------------------------- teachers
def optimal_action_masks(env: gym.Env) -> dict[int, np.ndarray]:
    """Per target, every pose's actions that shorten the BFS path by one (the Oracle's:
    ``env.unwrapped.optimal_actions()``). **Privileged.**

    :param env: an ObjectSearch-v0 env (wrapped or not)
    :return: target label id -> bool ``(n_poses, n_actions)`` (all False at goal and unreachable poses)
    """
    u = _object_search(env)
    nxt = np.asarray(u.grid.next_pose, dtype=np.int64)
    out = {}
    for lab in u.targets:
        dist = np.asarray(u.distances[lab], dtype=np.int64)
        out[int(lab)] = (dist[nxt] == dist[:, None] - 1) & (dist[:, None] > 0)
    return out


def episode_starts(env: gym.Env, episodes: Sequence[Episode]) -> tuple[np.ndarray, np.ndarray]:
    """Target label ids and start pose indices of episodes.

    :param env: the ObjectSearch-v0 env they belong to
    :param episodes: the episodes
    """
    from hiem_envs.scenes.catalogue import label_id

    u = _object_search(env)
    targets = np.array([label_id(e.target) for e in episodes], dtype=np.int64)
    poses = np.array([u.grid.index_of(*e.start_pose) for e in episodes], dtype=np.int64)
    if (poses < 0).any():
        raise ValueError(f"episode {int(np.argmax(poses < 0))} starts at a pose that is not free")
    return targets, poses


# ----------------------------------------------------------------------------- the flat network
class FlatPart(ImitationPart):
    """The DQN row's network (SB3 DQN on :class:`~hiem_sb3.HIEMTrunkExtractor`), taught by the Oracle.

    Roll-ins run ``n_envs`` episodes side by side on the env's own transition table and success
    rule (``grid.next_pose``, BFS distance 0; what ``ObjectSearchVectorEnv.step`` does), the learner
    acting on :class:`FrameTable` inputs through the DQN's own modules.

    :param model: an SB3 DQN whose features extractor is ``HIEMTrunkExtractor`` (e.g. the DQN row of
        ``hiem_sb3.reproduce.build_model``)
    :param env: the ObjectSearch-v0 env it acts in (wrapped or not)
    :param episodes: roll-in episodes, used in turn (cycled)
    :param n_envs: episodes rolled in at once
    :param epsilon: the learner's random-action rate in roll-ins (the evaluation's)
    :param max_episode_steps: episode limit (500, the env's)
    """

    name = "flat"

    def __init__(
        self,
        model: Any,
        env: gym.Env,
        episodes: Sequence[Episode],
        n_envs: int = 64,
        epsilon: float = 0.1,
        max_episode_steps: int = 500,
    ) -> None:
        q_net = getattr(getattr(model, "policy", None), "q_net", None)
        extractor = getattr(q_net, "features_extractor", None)
        if not isinstance(extractor, HIEMTrunkExtractor):
            raise TypeError(
                "FlatPart needs an SB3 DQN on HIEMTrunkExtractor (policy.q_net.features_extractor), "
                f"got {type(extractor).__name__}"
            )
        if not episodes:
            raise ValueError("FlatPart needs roll-in episodes")
        self.model, self.extractor = model, extractor
        self.q_net: Any = q_net
        self.device = model.device
        self.history = int(extractor.history)
        self.n_choices = int(model.action_space.n)
        self.table = FrameTable(env, extractor.resolution)
        u = _object_search(env)
        masks = optimal_action_masks(env)
        labs = sorted(masks)
        # per target slot: the Oracle's actions and the BFS distance of every pose
        self.slot_of = {lab: k for k, lab in enumerate(labs)}
        self.masks = np.stack([masks[lab] for lab in labs])  # (targets, poses, actions)
        self.distances = np.stack([np.asarray(u.distances[lab], dtype=np.int64) for lab in labs])
        self.next_pose = np.asarray(u.grid.next_pose, dtype=np.int64)
        self.start_targets, self.start_poses = episode_starts(env, episodes)
        self.n_envs, self.epsilon, self.max_episode_steps = int(n_envs), float(epsilon), int(max_episode_steps)
        self._next_episode = 0

    def q_values(self, poses: np.ndarray, targets: np.ndarray) -> th.Tensor:
        """The DQN's Q values on frame histories: its trunk and head, on :class:`FrameTable` inputs.

        :param poses: ``(B, T)`` pose histories
        :param targets: ``(B,)`` target label ids
        """
        seg, depth = self.table.tensors(poses, self.device)
        target = th.as_tensor(np.asarray(targets), dtype=th.long, device=self.device)
        q: th.Tensor = self.q_net.q_net(self.extractor.trunk.features(seg, depth, target))
        return q

    def logits(self, data: LabelledStates, index: np.ndarray) -> th.Tensor:
        return self.q_values(data.poses[index], data.targets[index])

    def parameters(self) -> list[nn.Parameter]:
        return list(self.q_net.parameters())

    def sync(self) -> None:
        self.model.policy.q_net_target.load_state_dict(self.q_net.state_dict())

    def _start(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        k = (self._next_episode + np.arange(n)) % len(self.start_poses)
        self._next_episode = int((self._next_episode + n) % len(self.start_poses))
        return self.start_targets[k], self.start_poses[k]

    def collect(self, n_states: int, beta: float, rng: np.random.Generator) -> tuple[LabelledStates, dict[str, Any]]:
        n = self.n_envs
        targets, poses = self._start(n)
        slots = np.array([self.slot_of[int(t)] for t in targets])
        history = push_history(np.zeros((n, self.history), dtype=np.int64), poses, np.ones(n, dtype=bool))
        steps = np.zeros(n, dtype=np.int64)
        log, ended, succeeded = _StateLog(), 0, 0
        every = np.ones((n, self.n_choices), dtype=bool)
        while log.count < n_states:
            labels = self.masks[slots, poses]
            log.add(history, targets, labels, every, -1)
            with th.no_grad():
                greedy = self.q_values(history, targets).argmax(dim=1).cpu().numpy()
            actions = np.where(rng.random(n) < self.epsilon, rng.integers(self.n_choices, size=n), greedy)
            # the Oracle, with probability beta: a random one of its shortest-path actions
            oracle = (rng.random((n, self.n_choices)) * labels).argmax(axis=1)
            actions = np.where(rng.random(n) < beta, oracle, actions)
            poses = self.next_pose[poses, actions]
            steps += 1
            success = self.distances[slots, poses] == 0
            done = success | (steps >= self.max_episode_steps)
            ended, succeeded = ended + int(done.sum()), succeeded + int(success.sum())
            if done.any():
                idx = np.flatnonzero(done)
                targets[idx], poses[idx] = self._start(len(idx))
                slots[idx] = [self.slot_of[int(t)] for t in targets[idx]]
                steps[idx] = 0
            history = push_history(history, poses, done)
        stats = {"rollin_episodes": ended, "rollin_success_rate": succeeded / ended if ended else float("nan")}
        return log.build(self.history, self.n_choices), stats


# ----------------------------------------------------------------------------- the hierarchy
class DAggerHierarchy(DecomposedPolicy):
    """A :class:`~hiem_sb3.privileged.oracles.DecomposedPolicy` that labels the states it visits with a
    teacher and lets the teacher act with probability ``beta``. **Privileged.**

    ``part="high"`` (learned high over the oracle low) labels every step with the greedy oracle
    high's choice over the valid sub-goals, and mixes at decisions; ``"proxy"`` / ``"low"``
    (oracle high over the learned low) label every step of an object sub-goal with the teacher's
    actions (:meth:`low_teacher`) and mix at every such step. With ``label_all_valid`` the low
    levels' states are labelled for every valid object sub-goal, not only the running one: the
    sub-goals the high level could choose there (most steps run the "random" sub-goal, which has
    nothing to teach).

    :param env: the ObjectSearch-v0 env
    :param part: "high", "proxy" or "low"
    :param model: the HIEM model whose part is learned
    :param beta: probability that the teacher acts
    :param label_all_valid: low levels: label each state for every valid object sub-goal (False:
        the running one only)
    :param seed: seed of the policy's and the mixture's generators
    :param kwargs: further ``DecomposedPolicy`` arguments (``oracle_switch``, ``exploration_rate``, ...)
    """

    def __init__(
        self,
        env: gym.Env,
        part: str,
        model: Any,
        beta: float = 0.0,
        label_all_valid: bool = True,
        seed: int | None = 0,
        **kwargs: Any,
    ) -> None:
        if part not in HIERARCHY_LEVELS:
            raise ValueError(f"unknown hierarchical part {part!r}; valid parts: {', '.join(HIERARCHY_LEVELS)}")
        high, low = HIERARCHY_LEVELS[part]
        super().__init__(env, high=high, low=low, model=model, seed=seed, **kwargs)
        self.part, self.beta, self.label_all_valid = part, float(beta), bool(label_all_valid)
        self.mix_rng = np.random.default_rng(None if seed is None else seed + 1)
        self.history = int(model.history)
        self.log = _StateLog()
        self.pose_history = np.zeros((1, self.history), dtype=np.int64)
        self._pose_now, self._target_now = 0, 0
        self._step_valid = np.ones(self.random_subgoal + 1, dtype=bool)
        self._teacher: int | None = None

    def _start_episode(self) -> None:
        super()._start_episode()
        self._episode_begins = True  # the episode's first frame fills the pose history

    def _valid(self, shares: np.ndarray) -> np.ndarray:
        # DecomposedPolicy.predict calls this once a step, after it has handled an episode start:
        # the step's hook to record the state (and, for the high level, label it)
        valid = super()._valid(shares)
        self._pose_now, self._target_now = self.maps.pose_index(), int(self.maps.env.target)
        begins = np.array([self._episode_begins])
        self.pose_history = push_history(self.pose_history, np.array([self._pose_now]), begins)
        self._episode_begins, self._step_valid, self._teacher = False, valid, None
        if self.part == "high":
            label = np.zeros(self.random_subgoal + 1, dtype=bool)
            label[self._high_teacher()] = True
            self.log.add(self.pose_history, self._target_now, label, valid, -1)
        return valid

    def _high_teacher(self) -> int:
        if self._teacher is None:
            self._teacher, _ = self._oracle_choice(self._step_valid, self._pose_now, self._target_now)
        return self._teacher

    def _choose(self, choice: int) -> None:
        if self.part == "high" and self.mix_rng.random() < self.beta:
            choice = self._high_teacher()
        super()._choose(choice)

    def low_teacher(self, pose: int, k: int, target: int) -> np.ndarray:
        """The low-level teacher's actions towards object sub-goal ``k`` (all False where it is
        reached or unreachable).

        ``part="proxy"``: every action on a shortest path to the sub-goal's reached poses. ``"low"``:
        those of them whose path arrives closest to the target (the oracle low's, ties included).

        :param pose: the current pose index
        :param k: object sub-goal index
        :param target: the target's label id
        """
        dist = self.maps.distances[k]
        nxt = np.asarray(self.maps.grid.next_pose[pose], dtype=np.int64)
        down = (dist[nxt] == dist[pose] - 1) & (dist[pose] > 0)
        if self.part == "low" and down.any():
            arrival, _ = self.maps._table(k, target)  # the oracle low's arrival pose from each pose
            d_target = self.maps.target_distances(target)
            after = np.where(down, d_target[np.maximum(arrival[nxt], 0)], np.iinfo(np.int64).max)
            down &= after == after.min()
        return down

    def _low_action(self, pose: int, target: int, *inputs: Any) -> int:
        # inputs: the learned low level's tensors and epsilon, passed on to DecomposedPolicy
        k = self.subgoal
        if self.part != "high":
            # the running sub-goal, and with label_all_valid every other one the high level could pick here
            ks = np.flatnonzero(self._step_valid[:-1]) if self.label_all_valid else np.array([k])
            for j in ks[ks != self.random_subgoal].tolist():
                label = self.low_teacher(pose, j, target)
                if label.any():
                    self.log.add(self.pose_history, target, label, np.ones_like(label), j)
            if k != self.random_subgoal and self.mix_rng.random() < self.beta:
                label = self.low_teacher(pose, k, target)
                if label.any():
                    return int(self.mix_rng.choice(np.flatnonzero(label)))
        return super()._low_action(pose, target, *inputs)


class HierarchyPart(ImitationPart):
    """One learned part of a HIEM model (``"high"``, ``"proxy"`` or ``"low"``), rolled in by
    :class:`DAggerHierarchy` through :func:`hiem_sb3.evaluate` on the given episodes.

    :param model: a :class:`hiem_sb3.HIEM` (any variant; for ``"high"`` one without termination
        head, as the h-DQN row) whose part is trained in place
    :param env: the ObjectSearch-v0 env (unwrapped observations: HIEM's)
    :param part: "high", "proxy" or "low"
    :param episodes: roll-in episodes, used in turn (cycled)
    :param epsilon: exploration of the learned part in roll-ins (the evaluation's)
    :param chunk: episodes per roll-in call
    :param seed: seed of the roll-in policy
    :param kwargs: further :class:`DAggerHierarchy` arguments (``oracle_switch`` ...)
    """

    def __init__(
        self,
        model: Any,
        env: gym.Env,
        part: str,
        episodes: Sequence[Episode],
        epsilon: float = 0.1,
        chunk: int = 5,
        seed: int = 0,
        **kwargs: Any,
    ) -> None:
        if part not in HIERARCHY_LEVELS:
            raise ValueError(f"unknown hierarchical part {part!r}; valid parts: {', '.join(HIERARCHY_LEVELS)}")
        if not episodes:
            raise ValueError("HierarchyPart needs roll-in episodes")
        self.name, self.model, self.env = part, model, env
        self.policy = model.policy
        self.device = model.device
        self.history = int(model.history)
        self.n_choices = int(self.policy.n_subgoals if part == "high" else self.policy.n_actions)
        self.table = FrameTable(env, model.resolution)
        self.episodes, self.epsilon, self.chunk = list(episodes), float(epsilon), int(chunk)
        self.roller = DAggerHierarchy(env, part, model, seed=seed, exploration_rate=epsilon, **kwargs)
        self._next_episode = 0

    @property
    def network(self) -> tuple[nn.Module, nn.Module]:
        """The trained network and its target network."""
        p = self.policy
        return {"high": (p.high, p.high_target), "proxy": (p.proxy, p.proxy_target), "low": (p.low, p.low_target)}[
            self.name
        ]

    def logits(self, data: LabelledStates, index: np.ndarray) -> th.Tensor:
        seg, depth = self.table.tensors(data.poses[index], self.device)
        target = th.as_tensor(data.targets[index], device=self.device)
        if self.name == "high":
            q, _ = self.policy.high(seg, depth, target)
            return q
        channel = self.policy.subgoal_channel(seg, th.as_tensor(data.subgoals[index], device=self.device))
        if self.name == "proxy":
            return self.policy.proxy(channel, depth)
        return self.policy.low(channel, depth, target)

    def parameters(self) -> list[nn.Parameter]:
        return list(self.network[0].parameters())

    def sync(self) -> None:
        online, target = self.network
        target.load_state_dict(online.state_dict())

    def collect(self, n_states: int, beta: float, rng: np.random.Generator) -> tuple[LabelledStates, dict[str, Any]]:
        roller = self.roller
        roller.beta, roller.log = beta, _StateLog()
        roller.mix_rng = np.random.default_rng(int(rng.integers(2**63)))
        roller.reset_stats()
        successes, n_episodes = 0.0, 0
        while roller.log.count < n_states:
            k = (self._next_episode + np.arange(self.chunk)) % len(self.episodes)
            self._next_episode = int((self._next_episode + self.chunk) % len(self.episodes))
            result = evaluate(
                roller,
                self.env,
                episodes=[self.episodes[i] for i in k],
                deterministic=False,
                exploration_rate=self.epsilon,
            )
            successes += result["success_rate"] * result["n_episodes"]
            n_episodes += int(result["n_episodes"])
        stats = {
            "rollin_episodes": n_episodes,
            "rollin_success_rate": successes / n_episodes,
            **{f"rollin_{k}": v for k, v in roller.stats().items()},
        }
        return roller.log.build(self.history, self.n_choices), stats


__all__ = [
    "HIERARCHY_LEVELS",
    "IMITATION_PARTS",
    "DAggerHierarchy",
    "FlatPart",
    "FrameTable",
    "HierarchyPart",
    "ImitationPart",
    "LabelledStates",
    "check_parts",
    "dagger",
    "episode_starts",
    "fit",
    "optimal_action_masks",
    "push_history",
    "teacher_nll",
]
