"""HIEM's fast training path does today's math: a plain re-statement of the updates and of acting.

The reference below is the HIEM of commit 2a1bd5f (before issue 22's speed-ups) written out
plainly: each network a chain of ``F.linear`` on the parameters of the policy's ``state_dict``
(so it reads no module code), separate forwards of s and s', one backward per network, torch's
own ``clip_grad_norm_`` and ``RMSprop``. The tests feed both the same batches (the same draws
from NumPy's generator) and ask for the same parameters after several updates, within float
tolerance, and for the same actions from the same states.
"""

from __future__ import annotations

import copy
import zlib
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnvWrapper
from torch.nn import functional as F

from hiem_sb3 import HIEM
from hiem_sb3.common.subgoals import (
    appeared_subgoals,
    downsample_depth,
    downsample_segmentation,
    label_shares,
    quantize_depth,
    quantize_shares,
    subgoal_shares,
    subgoal_thresholds,
    valid_subgoal_mask,
)
from tests.test_hiem import N_LABELS, SOFA, TV, FakeObjectSearchEnv

Params = dict[str, th.Tensor]

#: after the updates each parameter tensor has moved by the reference's move, within this share of
#: its norm: ||(p - p0) - (p_ref - p0)|| <= TOLERANCE ||p_ref - p0||. Float rounding in another
#: order gives at most 6e-5 here (RMSprop scales every gradient to its running size, so the
#: small residuals of nearly fitted Q-values carry their rounding into whole steps); a planted
#: change of the math (a margin, gamma, where RMSprop's eps goes) 0.03 and more
#: (test_a_planted_change_is_caught)
TOLERANCE = 1e-3


# ------------------------------------------------------------------ the reference networks
def _linear(p: Params, name: str, x: th.Tensor) -> th.Tensor:
    return F.linear(x, p[f"{name}.weight"], p[f"{name}.bias"])


def ref_high(p: Params, seg: th.Tensor, depth: th.Tensor, target: th.Tensor, n_labels: int) -> tuple[th.Tensor, ...]:
    """(features, Q_h, beta) of the high level ``p`` (keys without the ``high.`` prefix)."""
    maps = _linear(p, "reduce", seg).squeeze(-1)
    joint = th.cat(
        [
            F.relu(_linear(p, "seg_fc.0", maps.flatten(1))),
            F.relu(_linear(p, "depth_fc.0", depth.flatten(1))),
            F.relu(_linear(p, "target_fc.0", F.one_hot(target, n_labels).float())),
        ],
        dim=1,
    )
    features = F.relu(_linear(p, "fusion.0", joint))
    return features, _linear(p, "q_head", features), th.sigmoid(_linear(p, "term_head", features))


def ref_low(p: Params, channel: th.Tensor, depth: th.Tensor, target: th.Tensor | None, n_labels: int) -> th.Tensor:
    """Q over atomic actions of Q_l^e (with ``target``) or the proxy (``target=None``)."""
    parts = [F.relu(_linear(p, "seg_fc.0", channel.flatten(1))), F.relu(_linear(p, "depth_fc.0", depth.flatten(1)))]
    if target is not None:
        parts.append(F.relu(_linear(p, "target_fc.0", F.one_hot(target, n_labels).float())))
    return _linear(p, "q_head", F.relu(_linear(p, "fusion.0", th.cat(parts, dim=1))))


def ref_channel(seg: th.Tensor, subgoals: th.Tensor, labels: th.Tensor, random_subgoal: int) -> th.Tensor:
    """The sub-goal's label channel ``(B, T, r, r)``; zeros for "random"."""
    channel = seg[th.arange(seg.shape[0]), ..., labels[subgoals]]  # (B, T, r, r)
    return channel * (subgoals != random_subgoal).float().view(-1, 1, 1, 1)


def masked(values: th.Tensor, mask: th.Tensor) -> th.Tensor:
    return values.masked_fill(~mask, float("-inf"))


class Reference:
    """Today's HIEM update, restated: the networks' parameters, RMSprop optimisers and losses.

    :param model: the HIEM whose settings and (current) parameters it starts from
    """

    NETS = ("high", "low", "proxy")

    def __init__(self, model: HIEM) -> None:
        self.m = copy.copy(model)  # its settings as they are now
        state = {k: v.detach().clone() for k, v in model.policy.state_dict().items()}
        self.start = {k: v.clone() for k, v in state.items()}
        self.labels = state["_subgoal_labels"]
        self.online: dict[str, Params] = {}
        self.target: dict[str, Params] = {}
        self.optimizers: dict[str, th.optim.RMSprop] = {}
        for net in self.NETS:
            self.online[net] = {k[len(net) + 1 :]: v for k, v in state.items() if k.startswith(f"{net}.")}
            self.target[net] = {k[len(net) + 8 :]: v for k, v in state.items() if k.startswith(f"{net}_target.")}
            frozen = not any(p.requires_grad for p in getattr(model.policy, net).parameters())
            for key, value in self.online[net].items():
                live = getattr(model.policy, net).get_parameter(key).requires_grad
                value.requires_grad_(live)
            group = model.policy.optimizers()[self.NETS.index(net)].param_groups[0]
            if not frozen:
                self.optimizers[net] = th.optim.RMSprop(
                    [v for v in self.online[net].values() if v.requires_grad],
                    lr=group["lr"],
                    alpha=group["alpha"],
                    eps=group["eps"],
                    foreach=False,
                )

    def losses(self, d: Any) -> dict[str, th.Tensor]:
        """compute_losses of commit 2a1bd5f, one forward per input."""
        m, n_labels, rnd = self.m, self.m.n_labels, self.m.random_subgoal
        h, ht = self.online["high"], self.target["high"]
        sg = d.subgoals
        rows = th.arange(sg.shape[0])
        f_s, q, _ = ref_high(h, d.seg, d.depth, d.target, n_labels)
        f_n, q_next, beta_next = ref_high(h, d.next_seg, d.next_depth, d.target, n_labels)
        with th.no_grad():
            _, q_next_target, beta_next_target = ref_high(ht, d.next_seg, d.next_depth, d.target, n_labels)
        if not m.use_termination:  # beta' fixed: 0 (the paper's), 1 (the authors' h-DQN code)
            beta_next, beta_u = th.zeros_like(q_next), th.full_like(q_next, m.fixed_termination)
        else:
            beta_u = beta_next_target if m.beta_next_from == "target" else beta_next.detach()
        with th.no_grad():
            still_valid = d.next_valid[rows, sg]
            chosen = still_valid & ((d.forced_ends < 0.5) | (m.beta_forced == "invalid"))
            beta = th.where(chosen, beta_u[rows, sg], th.ones_like(d.forced_ends))
            best = masked(q_next.detach(), d.next_valid).argmax(1)
            u = (1 - beta) * q_next_target[rows, sg] + beta * q_next_target[rows, best]
            if m.use_termination:
                u = u - m.deliberation_cost * beta * chosen.float()
            target_r = d.extrinsic_rewards + m.gamma * (1 - d.dones) * u
            if m.return_lower_bound:
                target_r = th.maximum(target_r, d.returns)
        out = {"high_loss": ((q[rows, sg] - target_r) ** 2).mean()}
        margin = m.termination_margin + m.deliberation_cost
        if m.use_termination and m.termination_update == "head":
            beta_s = th.sigmoid(_linear(h, "term_head", f_s.detach()))[rows, sg]
            qd = q.detach()
            f = qd[rows, sg] - masked(qd, d.valid).max(1).values + margin
            loss = th.where(f >= 0, beta_s * f, (1 - beta_s) * (-f))
            w = d.valid[rows, sg].float()
            out["termination_loss"] = (loss * w).sum() / w.sum().clamp(min=1.0)
        elif m.use_termination:
            qn = q_next.detach()
            valid = d.next_valid.float()
            eps = m.exploration_rate if m.termination_value == "behaviour" else 0.0
            value = (1 - eps) * masked(qn, d.next_valid).max(1).values + eps * (qn * valid).sum(1) / valid.sum(1).clamp(
                min=1.0
            )
            w = (1 - d.dones) * (1 - d.forced_ends) * d.next_valid[rows, sg].float()
            adv = qn[rows, sg] - value + margin
            out["termination_loss"] = (beta_next[rows, sg] * adv * w).sum() / w.sum().clamp(min=1.0)
        channel = ref_channel(d.seg, sg, self.labels, rnd)
        next_channel = ref_channel(d.next_seg, sg, self.labels, rnd)
        is_object = (sg != rnd).float()
        if m.trains_low:
            q_low = ref_low(self.online["low"], channel, d.depth, d.target, n_labels)[rows, d.actions]
            if m.low_random_rows:
                out["low_loss"] = ((q_low - target_r) ** 2).mean()
            else:
                out["low_loss"] = ((q_low - target_r) ** 2 * is_object).sum() / is_object.sum().clamp(min=1.0)
        if "proxy" in self.optimizers and m.trains_proxy and is_object.sum() > 0:
            p, pt = self.online["proxy"], self.target["proxy"]
            with th.no_grad():
                best_a = ref_low(p, next_channel, d.next_depth, None, n_labels).argmax(1)
                q_np = ref_low(pt, next_channel, d.next_depth, None, n_labels)[rows, best_a]
                target_i = d.intrinsic_rewards + m.gamma * (1 - d.proxy_dones) * q_np
            q_proxy = ref_low(p, channel, d.depth, None, n_labels)[rows, d.actions]
            out["proxy_loss"] = ((q_proxy - target_i) ** 2 * is_object).sum() / is_object.sum()
        return out

    def update(self, d: Any) -> None:
        """One gradient step of every network that learns on the batch ``d``."""
        losses = self.losses(d)
        per_net = {
            "high": losses["high_loss"] + losses.get("termination_loss", th.zeros(())),
            "low": losses.get("low_loss"),
            "proxy": losses.get("proxy_loss"),
        }
        for net, loss in per_net.items():
            if net not in self.optimizers or loss is None or not loss.requires_grad:
                continue
            optimizer = self.optimizers[net]
            optimizer.zero_grad()
            loss.backward()
            params = self.online[net]
            if net == "high" and self.m.termination_update == "head" and self.m.use_termination:
                head = [v for k, v in params.items() if k.startswith("term_head.") and v.requires_grad]
                rest = [v for k, v in params.items() if not k.startswith("term_head.") and v.requires_grad]
                th.nn.utils.clip_grad_norm_(rest, self.m.max_grad_norm)
                th.nn.utils.clip_grad_norm_(head, self.m.max_grad_norm)
            else:
                th.nn.utils.clip_grad_norm_([v for v in params.values() if v.requires_grad], self.m.max_grad_norm)
            optimizer.step()


# ------------------------------------------------------------------ the reference acting
def ref_frame(obs: dict[str, np.ndarray], n_labels: int, r: int, max_depth: float) -> tuple[np.ndarray, ...]:
    """(seg, depth, target, shares) of a batched raw observation, as commit 2a1bd5f's make_frame."""
    seg = np.asarray(obs["segmentation"])
    return (
        quantize_shares(downsample_segmentation(seg, n_labels, r, channels_last=True)),
        quantize_depth(downsample_depth(obs["depth"], r), max_depth),
        np.asarray(obs["target"], dtype=np.int64).reshape(seg.shape[0]),
        label_shares(seg, n_labels),
    )


def ref_step(
    model: HIEM,
    state: list[np.ndarray],
    obs: dict[str, np.ndarray],
    starts: np.ndarray,
    deterministic: bool,
    epsilon: float,
    alpha: float,
    high_epsilon: float,
    proxy_epsilon: float,
    params: Params | None = None,
) -> np.ndarray:
    """_hierarchy_step of commit 2a1bd5f (``state``: subgoal, option_steps, episode_steps, seg,
    depth, visible, updated in place) with the networks ``params`` (default: the model's); the
    actions. Reads NumPy's global generator as it did."""
    m, ids = model, np.asarray(model.subgoal_label_ids, dtype=np.int64)
    params = params or {k: v.detach().clone() for k, v in m.policy.state_dict().items()}
    net = {n: {k[len(n) + 1 :]: v for k, v in params.items() if k.startswith(f"{n}.")} for n in Reference.NETS}
    seg_f, depth_f, target, shares = ref_frame(obs, m.n_labels, m.resolution, m.max_depth)
    subgoal, option_steps, episode_steps, seg, depth, vis = state
    new = [seg_f, depth_f, shares > 0]
    for k, frame in zip((3, 4, 5), new, strict=True):
        rolled = np.concatenate([state[k][:, 1:], frame[:, None]], axis=1)
        rolled[starts] = frame[starts, None]
        state[k] = rolled
    subgoal[starts], option_steps[starts], episode_steps[starts] = -1, 0, 0
    seg, depth, vis = state[3], state[4], state[5]
    n = len(subgoal)
    valid = valid_subgoal_mask(vis, m.subgoal_label_ids)
    running = subgoal >= 0
    is_object = running & (subgoal != m.random_subgoal)
    share = subgoal_shares(shares, np.maximum(subgoal, 0), m.subgoal_label_ids)
    reached = is_object & (share >= subgoal_thresholds(m.intrinsic_threshold, subgoal, m.subgoal_label_ids))
    if m.option_end == "invalid":
        lost = is_object & ~vis.any(axis=1)[np.arange(n), ids[np.clip(subgoal, 0, len(ids) - 1)]]
    else:
        lost = is_object & (share <= 0.0)
    forced = reached | lost | (running & (option_steps >= m.max_option_steps))
    if m.random_option_end == "new_sight":
        forced |= (subgoal == m.random_subgoal) & appeared_subgoals(vis, m.subgoal_label_ids)
    ended = running & forced
    seg_t = th.from_numpy(seg.astype(np.float32) / np.float32(255))
    depth_t = th.from_numpy(depth.astype(np.float32) / np.float32(255))
    target_t = th.as_tensor(target)
    if (~running | ended).any() or (m.use_termination and running.any()):
        _, q_high, beta = ref_high(net["high"], seg_t, depth_t, target_t, m.n_labels)
        if m.use_termination:
            beta_sg = beta[th.arange(n), th.as_tensor(np.maximum(subgoal, 0))].numpy()
            ended |= running & ~forced & (beta_sg > 0.5 if deterministic else np.random.rand(n) < beta_sg)
        choose = ~running | ended
        greedy = masked(q_high, th.as_tensor(valid)).argmax(1).numpy()
        explore = np.random.rand(n) < (0.0 if deterministic else high_epsilon)
        for i in np.flatnonzero(choose):
            subgoal[i] = np.random.choice(np.flatnonzero(valid[i])) if explore[i] else greedy[i]
        option_steps[choose] = 0
    if deterministic:
        use_proxy, explore = np.full(n, alpha > 0.5), np.zeros(n, dtype=bool)
    else:
        use_proxy = np.random.rand(n) < alpha
        explore = np.random.rand(n) < np.where(use_proxy, proxy_epsilon, epsilon)
    is_random = subgoal == m.random_subgoal
    actions = np.random.randint(m.policy.n_actions, size=n)
    sg_t = th.as_tensor(subgoal)
    channel = ref_channel(seg_t, sg_t, params["_subgoal_labels"], m.random_subgoal)
    for rows, name, tgt in (
        (np.flatnonzero(use_proxy & ~explore & ~is_random), "proxy", None),
        (np.flatnonzero(~use_proxy & ~explore & ~is_random), "low", target_t),
    ):
        if rows.size:
            idx = th.as_tensor(rows)
            q = ref_low(net[name], channel[idx], depth_t[idx], None if tgt is None else tgt[idx], m.n_labels)
            actions[rows] = q.argmax(1).numpy()
    if deterministic:
        for i in np.flatnonzero(is_random):
            key = int(zlib.crc32(seg[i].tobytes())) ^ int(episode_steps[i])
            actions[i] = np.random.default_rng(key).integers(m.policy.n_actions)
    option_steps += 1
    episode_steps += 1
    return actions


# ------------------------------------------------------------------ helpers
class TaskEnv(FakeObjectSearchEnv):
    """The fake corridor with a scene task (its targets and success thresholds) for hindsight relabelling."""

    targets = (SOFA, TV)
    label_thresholds = np.full(N_LABELS, 0.2, dtype=np.float32)


def vec_model(n_envs: int = 3, **kwargs: Any) -> HIEM:
    settings: dict[str, Any] = {
        "learning_starts": 0,
        "train_freq": 4,
        "batch_size": 32,
        "learning_rate": 1e-3,
        "policy_kwargs": {"net_arch": 32},
        "seed": 0,
        **kwargs,
    }
    return HIEM("CnnPolicy", make_vec_env(TaskEnv, n_envs=n_envs, seed=0), **settings)


def filled(model: HIEM, frames: int = 240) -> HIEM:
    """The model after ``frames`` random frames (no update: its train is skipped)."""
    train, model.train = model.train, lambda *args, **kwargs: None  # type: ignore[method-assign]
    model.learn(frames)
    model.train = train  # type: ignore[method-assign]
    return model


def assert_close_params(model: HIEM, ref: Reference, tolerance: float = TOLERANCE) -> None:
    state = model.policy.state_dict()
    for net in Reference.NETS:
        for key, expected in ref.online[net].items():
            name = f"{net}.{key}"
            moved = (expected.detach() - ref.start[name]).norm()
            off = (state[name] - expected.detach()).norm()
            assert off <= tolerance * moved, f"{name}: off by {float(off / max(moved, 1e-30)):.3g} of its move"
        for key, expected in ref.target[net].items():
            assert th.equal(state[f"{net}_target.{key}"], expected), f"{net}_target.{key} moved"


def train_both(model: HIEM, ref: Reference, calls: int = 3, steps: int = 4, seed: int = 7) -> None:
    """``calls`` train calls of ``steps`` gradient steps each, on the same draws."""
    for call in range(calls):
        np.random.seed(seed + call)
        batches = [model.replay_buffer.sample(model.batch_size) for _ in range(steps)]
        for batch in batches:
            ref.update(batch)
        np.random.seed(seed + call)
        model.train(steps, model.batch_size)


CASES: dict[str, dict[str, Any]] = {
    "paper": {"random_option_end": "steps"},
    "defaults": {},
    "trunk termination, online beta, behaviour value": {
        "termination_update": "trunk",
        "beta_next_from": "online",
        "termination_value": "behaviour",
        "deliberation_cost": 0.01,
    },
    "observed-return bounds, random rows, hindsight": {
        "return_lower_bound": True,
        "low_random_rows": True,
        "hindsight_fraction": 0.5,
    },
    "h-dqn": {"variant": "h-dqn"},
    "h-dqn, the authors' code": {"variant": "h-dqn", "fixed_termination": 1.0, "option_end": "never"},
    "beta' forced only where invalid": {"random_option_end": "steps", "beta_forced": "invalid"},
    "hiem-proxy": {"variant": "hiem-proxy"},
    "hiem-term": {"variant": "hiem-term"},
}


# ------------------------------------------------------------------ the tests
@pytest.mark.parametrize("case", list(CASES))
def test_updates_give_the_reference_parameters(case: str) -> None:
    kwargs = dict(CASES[case])
    model = filled(vec_model(**kwargs))
    model.exploration_rate = 0.3
    ref = Reference(model)
    train_both(model, ref)
    assert_close_params(model, ref)


def test_a_frozen_proxy_stays_as_the_reference_keeps_it() -> None:
    model = vec_model()
    model.policy.proxy.requires_grad_(False)
    filled(model)
    proxy = {k: v.clone() for k, v in model.policy.proxy.state_dict().items()}
    ref = Reference(model)
    train_both(model, ref)
    assert_close_params(model, ref)
    assert all(th.equal(v, model.policy.proxy.state_dict()[k]) for k, v in proxy.items())


def test_compute_losses_are_the_reference_losses() -> None:
    model = filled(vec_model(termination_update="trunk"))
    ref = Reference(model)
    train_both(model, ref, calls=1)  # away from the initial weights
    data = model.replay_buffer.sample(32)
    mine, theirs = model.compute_losses(data), ref.losses(data)
    assert set(mine) == set(theirs)
    for key in mine:
        th.testing.assert_close(mine[key], theirs[key], rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize(
    "plant",
    ["margin", "gamma", "eps", "learning rate", "no clip", "one update fewer"],
)
def test_a_planted_change_is_caught(plant: str) -> None:
    """The tolerance is tight enough: small changes of the math fail the comparison."""
    model = filled(vec_model(random_option_end="steps", max_grad_norm=1.0))
    ref = Reference(model)
    if plant == "margin":
        model.termination_margin += 0.001
    elif plant == "gamma":
        model.gamma -= 0.001
    elif plant == "learning rate":
        model.learning_rate = 1.001e-3
        model._setup_lr_schedule()
    elif plant == "no clip":
        model.max_grad_norm = 1e6
    elif plant == "eps":
        for group in (g for o in model.policy.optimizers() for g in o.param_groups):
            group["eps"] = group["eps"] ** 2  # sqrt(avg + eps) for sqrt(avg) + eps
    if plant == "one update fewer":
        np.random.seed(3)
        batches = [model.replay_buffer.sample(32) for _ in range(4)]
        for batch in batches[:-1]:
            ref.update(batch)
        np.random.seed(3)
        model.train(4, 32)
    else:
        train_both(model, ref)
    with pytest.raises(AssertionError):
        assert_close_params(model, ref)


class Recorder(VecEnvWrapper):
    """Keeps every observation, episode end and action that passes."""

    def __init__(self, venv: Any) -> None:
        super().__init__(venv)
        self.observations: list[dict[str, np.ndarray]] = []
        self.dones: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []

    def reset(self) -> Any:
        obs = self.venv.reset()
        self.observations.append(copy.deepcopy(obs))
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self.actions.append(np.array(actions))
        self.venv.step_async(actions)

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        self.observations.append(copy.deepcopy(obs))
        self.dones.append(np.array(dones))
        return obs, rewards, dones, infos


class RandomState(BaseCallback):
    """NumPy's generator state when the rollout starts (the first action is drawn next)."""

    def __init__(self) -> None:
        super().__init__()
        self.state: Any = None

    def _on_rollout_start(self) -> None:
        if self.state is None:
            self.state = np.random.get_state()

    def _on_step(self) -> bool:
        return True


@pytest.mark.parametrize("variant", ["hiem", "h-dqn"])
def test_the_rollouts_take_the_reference_actions(variant: str) -> None:
    steps, n_envs = 120, 4
    env = Recorder(make_vec_env(FakeObjectSearchEnv, n_envs=n_envs, seed=1))
    model = HIEM(
        "CnnPolicy",
        env,
        variant=variant,
        learning_starts=0,
        train_freq=steps,  # one rollout, acting on the initial networks
        exploration_initial_eps=0.3,
        exploration_final_eps=0.3,
        fixed_alpha=None if variant == "hiem" else 1.0,
        alpha_initial=0.5,
        alpha_final=0.5,
        policy_kwargs={"net_arch": 32},
        seed=0,
    )
    with th.no_grad():  # Q-values far apart enough that rounding picks no other argmax
        for p in model.policy.parameters():
            p.mul_(4.0)
    params = {k: v.detach().clone() for k, v in model.policy.state_dict().items()}
    start = RandomState()
    model.learn(steps * n_envs, callback=start)  # one rollout, then one update
    np.random.set_state(start.state)
    state = [np.array(s) for s in model.initial_state(n_envs)]
    starts = np.ones(n_envs, dtype=bool)
    for t in range(steps):
        actions = ref_step(model, state, env.observations[t], starts, False, 0.3, 0.5, 0.1, 0.1, params)
        np.testing.assert_array_equal(actions, env.actions[t], err_msg=f"step {t}")
        np.testing.assert_array_equal(model.replay_buffer.subgoals[t], state[0], err_msg=f"step {t}")
        starts = env.dones[t]


@pytest.mark.parametrize("deterministic", [False, True])
def test_predict_takes_the_reference_actions(deterministic: bool) -> None:
    env = make_vec_env(FakeObjectSearchEnv, n_envs=5, seed=2)
    model = HIEM("CnnPolicy", env, policy_kwargs={"net_arch": 32}, seed=0, fixed_alpha=0.0 if deterministic else None)
    with th.no_grad():
        for p in model.policy.parameters():
            p.mul_(4.0)
    model.exploration_rate, model.alpha = (0.0, 0.0) if deterministic else (0.2, 0.6)
    eps, alpha = model.exploration_rate, model.alpha
    obs, state, starts = env.reset(), None, np.ones(5, dtype=bool)
    ref_state = [np.array(s) for s in model.initial_state(5)]
    for t in range(80):
        np.random.seed(t)
        actions, state = model.predict(obs, state, starts, deterministic=deterministic)
        np.random.seed(t)
        ref_actions = ref_step(model, ref_state, obs, starts, deterministic, eps, alpha, eps, eps)
        np.testing.assert_array_equal(actions, ref_actions, err_msg=f"step {t}")
        for mine, theirs in zip(state, ref_state, strict=True):
            np.testing.assert_array_equal(mine, theirs)
        obs, _, starts, _ = env.step(actions)


def test_kept_reduced_maps_are_those_of_the_whole_history() -> None:
    """The training loop reduces only each new frame; after pushes, episode starts, an update of the
    weights and a state it did not make, its maps are those of reducing the whole history."""
    from hiem_sb3.hiem.acting import ReducedMaps, push, reduce_frames

    model = vec_model()
    reduce = model.policy.high.reduce
    rng = np.random.default_rng(0)
    kept, state = ReducedMaps(), model.initial_state(3)
    for step in range(12):
        seg = rng.integers(0, 256, size=state.seg[:, 0].shape, dtype=np.uint8)
        frame = state_frame(seg, rng)
        starts = rng.random(3) < 0.3 if step else np.ones(3, dtype=bool)
        before, state = state, push(state, frame, seg.sum(axis=(1, 2)) > 0, starts)
        if step == 6:
            with th.no_grad():
                reduce.weight.add_(0.1)  # an update
        if step == 9:
            before = copy.deepcopy(before)  # a state from elsewhere (a load, a reset)
        maps = kept.update(reduce, before, state, frame, starts)
        whole = reduce_frames(reduce, state.seg, th.device("cpu")).view(3, -1)
        th.testing.assert_close(maps, whole, rtol=0, atol=0)


def state_frame(seg: np.ndarray, rng: np.random.Generator) -> Any:
    from hiem_sb3.common.buffers import HIEMFrame

    return HIEMFrame(seg, rng.integers(0, 256, size=seg.shape[:3], dtype=np.uint8), np.full(len(seg), SOFA))


def test_the_shallow_image_transpose_gives_sb3s_observations(tmp_path: Any) -> None:
    """HIEM's env wrapper transposes ``rgb`` as SB3's VecTransposeImage does, without copying the
    other keys, and a saved model loads with an env (the same spaces)."""
    from stable_baselines3.common.vec_env import VecTransposeImage

    from hiem_sb3.common.vec_env import ShallowVecTransposeImage

    model = vec_model()
    assert isinstance(model.env, ShallowVecTransposeImage)
    inner = model.env.venv
    sb3 = VecTransposeImage(inner)
    obs = inner.reset()
    theirs, ours = sb3.transpose_observations(obs), model.env.transpose_observations(obs)
    assert set(theirs) == set(ours) and ours is not obs
    for key in theirs:
        np.testing.assert_array_equal(theirs[key], ours[key])
    assert ours["depth"] is obs["depth"] and ours["rgb"].shape[1] == 3  # no copy; channels first
    assert model.env.observation_space == sb3.observation_space
    model.save(tmp_path / "m.zip")
    HIEM.load(tmp_path / "m.zip", env=make_vec_env(TaskEnv, n_envs=3, seed=0))


def test_the_buffers_sub_goal_channels_are_the_gathered_ones() -> None:
    from hiem_sb3.common.buffers import shared_history

    model = filled(vec_model())
    np.random.seed(5)
    data = model.replay_buffer.sample(64)
    both = shared_history(data.seg, data.next_seg)
    assert both is not None and (data.subgoals == model.random_subgoal).any()
    assert th.equal(data.channel, model.policy.subgoal_channel(both, data.subgoals))
