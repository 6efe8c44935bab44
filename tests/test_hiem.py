"""HIEM algorithm tests on hand-made tensors and a tiny fake ObjectSearch-like env."""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import KVWriter, Logger
from torch.nn import functional as F

from hiem_sb3 import HIEM
from hiem_sb3.hiem.hiem import VARIANTS, high_level_target, termination_loss
from hiem_sb3.hiem.policies import masked_argmax, masked_max

N_LABELS = 41
SOFA, TV = 5, 6  # object label ids of the catalogue
RES = 16


class FakeObjectSearchEnv(gym.Env):
    """A corridor: moving forward makes the sofa grow in the view; a TV is always in a corner.

    Same spaces as ObjectSearch-v0 (small images). Actions: 0 forward, 1 backward, 2-5 no-op.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, length: int = 6, success_threshold: float = 0.2) -> None:
        self.length = length
        self.success_threshold = success_threshold
        self.observation_space = spaces.Dict(
            {
                "rgb": spaces.Box(0, 255, (RES, RES, 3), np.uint8),
                "segmentation": spaces.Box(0, N_LABELS - 1, (RES, RES), np.uint8),
                "depth": spaces.Box(0.0, 10.0, (RES, RES), np.float32),
                "target": spaces.Discrete(N_LABELS),
            }
        )
        self.action_space = spaces.Discrete(6)
        self.pos = 0
        self.steps = 0

    def _obs(self) -> dict[str, Any]:
        seg = np.full((RES, RES), 1, dtype=np.uint8)  # wall
        seg[RES // 2 :] = 2  # floor
        half = 1 + self.pos  # sofa square grows as we approach
        c = RES // 2
        seg[c - half : c + half, c - half : c + half] = SOFA
        seg[:2, :2] = TV
        depth = np.full((RES, RES), float(self.length - self.pos), dtype=np.float32)
        rgb = np.repeat(seg[..., None] * 5, 3, axis=2).astype(np.uint8)
        return {"rgb": rgb, "segmentation": seg, "depth": depth, "target": SOFA}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.pos = int(self.np_random.integers(0, 2))
        self.steps = 0
        return self._obs(), {}

    def step(self, action: int):
        self.pos = int(np.clip(self.pos + (action == 0) - (action == 1), 0, self.length))
        self.steps += 1
        share = float((self._obs()["segmentation"] == SOFA).mean())
        success = share >= self.success_threshold
        truncated = self.steps >= 50 and not success
        return self._obs(), float(success), success, truncated, {"is_success": success}


def small_model(env: Any = None, **kwargs: Any) -> HIEM:
    defaults: dict[str, Any] = {
        "learning_starts": 50,
        "train_freq": 4,
        "batch_size": 16,
        "target_update_interval": 100,
        "policy_kwargs": {"net_arch": 32},
        "seed": 0,
    }
    defaults.update(kwargs)
    return HIEM("CnnPolicy", env or FakeObjectSearchEnv(), **defaults)


# --------------------------------------------------------------------------- targets
def _target_inputs(beta: float, valid_sg: bool = True, forced: float = 0.0) -> dict[str, th.Tensor]:
    # 3 sub-goals; running sg = 0; online net prefers sg 2 among the valid ones (1 is invalid)
    return {
        "q_next_target": th.tensor([[1.0, 5.0, 3.0]]),
        "q_next_online": th.tensor([[0.0, 9.0, 2.0]]),
        "beta_next": th.tensor([[beta, 0.5, 0.5]]),
        "subgoals": th.tensor([0]),
        "next_valid": th.tensor([[valid_sg, False, True]]),
        "forced_ends": th.tensor([forced]),
        "rewards": th.tensor([0.5]),
        "dones": th.tensor([0.0]),
    }


@pytest.mark.parametrize(("beta", "expected_u"), [(0.0, 1.0), (1.0, 3.0), (0.25, 0.75 * 1.0 + 0.25 * 3.0)])
def test_u_and_high_level_target(beta: float, expected_u: float) -> None:
    r, u = high_level_target(**_target_inputs(beta), gamma=0.9)
    # beta = 0: continue the option, value of sg by the target net; beta = 1: switch to the
    # online argmax over *valid* sub-goals (2, not the invalid 1), valued by the target net (3)
    assert u.item() == pytest.approx(expected_u)
    assert r.item() == pytest.approx(0.5 + 0.9 * expected_u)


def test_deliberation_cost_charges_chosen_switches_only() -> None:
    _, u = high_level_target(**_target_inputs(0.25), gamma=0.9, switch_cost=0.4)
    assert u.item() == pytest.approx(0.75 * 1.0 + 0.25 * 3.0 - 0.25 * 0.4)
    _, u_forced = high_level_target(**_target_inputs(0.25, forced=1.0), gamma=0.9, switch_cost=0.4)
    assert u_forced.item() == pytest.approx(3.0)  # the option ended anyway: no switch was chosen
    _, u_invalid = high_level_target(**_target_inputs(0.25, valid_sg=False), gamma=0.9, switch_cost=0.4)
    assert u_invalid.item() == pytest.approx(3.0)


def test_target_is_reward_when_done() -> None:
    inputs = _target_inputs(0.0)
    inputs["dones"] = th.tensor([1.0])
    r, _ = high_level_target(**inputs, gamma=0.9)
    assert r.item() == pytest.approx(0.5)


def test_invalid_or_ended_subgoal_forces_termination() -> None:
    _, u_invalid = high_level_target(**_target_inputs(0.0, valid_sg=False), gamma=0.9)
    _, u_forced = high_level_target(**_target_inputs(0.0, forced=1.0), gamma=0.9)
    assert u_invalid.item() == pytest.approx(3.0)  # as with beta' = 1
    assert u_forced.item() == pytest.approx(3.0)


def test_termination_gradient_sign() -> None:
    logits = th.zeros(2, 3, requires_grad=True)
    beta = th.sigmoid(logits)
    q_next = th.tensor([[4.0, 1.0, 0.0], [1.0, 4.0, 0.0]])  # row 0: sg 0 is best; row 1: sg 0 is worse
    valid = th.ones(2, 3, dtype=th.bool)
    loss = termination_loss(beta, q_next, th.tensor([0, 0]), valid, th.ones(2), margin=0.005)
    loss.backward()
    assert logits.grad is not None
    # gradient descent lowers beta where continuing is best (A + xi > 0) ...
    assert logits.grad[0, 0] > 0
    # ... and raises it where another sub-goal is better (A + xi < 0)
    assert logits.grad[1, 0] < 0
    # only the running sub-goal's termination gets gradient
    assert th.all(logits.grad[:, 1:] == 0)
    # V of the epsilon-greedy high level: a sub-goal above the mean but below the max is kept
    # for epsilon = 1 (V = mean) and dropped for epsilon = 0 (V = max)
    q_mid = th.tensor([[3.0, 4.0, 0.0]])
    for epsilon, sign in ((0.0, -1), (1.0, 1)):
        logits3 = th.zeros(1, 3, requires_grad=True)
        termination_loss(
            th.sigmoid(logits3), q_mid, th.tensor([0]), th.ones(1, 3, dtype=th.bool), th.ones(1), 0.0, epsilon
        ).backward()
        assert logits3.grad is not None and sign * logits3.grad[0, 0] > 0
    # the margin makes termination slightly costly when all values are equal
    logits2 = th.zeros(1, 2, requires_grad=True)
    termination_loss(
        th.sigmoid(logits2), th.zeros(1, 2), th.tensor([0]), th.ones(1, 2, dtype=th.bool), th.ones(1), 0.005
    ).backward()
    assert logits2.grad is not None and logits2.grad[0, 0] > 0


def test_masking() -> None:
    values = th.tensor([[5.0, 1.0, 2.0], [0.0, -1.0, 7.0]])
    mask = th.tensor([[False, True, True], [True, True, False]])
    np.testing.assert_array_equal(masked_argmax(values, mask).numpy(), [2, 0])
    np.testing.assert_allclose(masked_max(values, mask).numpy(), [2.0, 0.0])


def test_chosen_subgoals_are_valid() -> None:
    model = small_model()
    env = FakeObjectSearchEnv()
    lookup = {label: k for k, label in enumerate(model.subgoal_label_ids)}
    allowed = {lookup[SOFA], lookup[TV], model.random_subgoal}  # visible in the fake env
    # make the invalid sub-goals look best to the high level: masking must still exclude them
    with th.no_grad():
        model.policy.high.q_head.bias.fill_(0.0)
        model.policy.high.q_head.bias[lookup[16]] = 100.0
    for deterministic, eps in ((True, 0.0), (False, 1.0)):
        model.exploration_rate = eps
        obs, _ = env.reset(seed=0)
        state, start = None, True
        for _ in range(30):
            action, state = model.predict(obs, state, np.array([start]), deterministic=deterministic)
            start = False
            assert int(state.subgoal[0]) in allowed
            obs, *_ = env.step(int(action))
    assert model.subgoal_labels(state)[0] in (SOFA, TV, -1)


# --------------------------------------------------------------------------- variants
@pytest.mark.parametrize(
    ("variant", "termination", "alpha", "trains_low", "trains_proxy"),
    [
        ("hiem", True, None, True, True),
        ("hiem-proxy", True, 0.0, True, False),
        ("hiem-low", True, 1.0, False, True),
        ("hiem-term", False, None, True, True),
        ("h-dqn", False, 1.0, False, True),
    ],
)
def test_variant_flags(
    variant: str, termination: bool, alpha: float | None, trains_low: bool, trains_proxy: bool
) -> None:
    model = small_model(variant=variant)
    assert set(VARIANTS) == {"hiem", "hiem-proxy", "hiem-low", "hiem-term", "h-dqn"}
    assert model.use_termination is termination
    assert model.fixed_alpha == alpha
    assert model.trains_low is trains_low and model.trains_proxy is trains_proxy
    if alpha is None:
        assert model.alpha == 1.0 and model._alpha_at(0.0) == 0.0  # alpha decays 1 -> 0
    else:
        assert model.alpha == alpha and model._alpha_at(0.0) == alpha


def test_flags_reach_variants_and_override() -> None:
    hdqn_by_flags = small_model(use_termination=False, fixed_alpha=1.0)
    assert (hdqn_by_flags.use_termination, hdqn_by_flags.fixed_alpha) == (False, 1.0)
    assert small_model(variant="h-dqn", use_termination=True).use_termination


def test_disabled_parts_are_not_trained() -> None:
    model = small_model(variant="h-dqn")
    low_before = [p.clone() for p in model.policy.low.parameters()]
    term_before = model.policy.high.term_head.weight.clone()
    model.learn(200)
    assert all(th.equal(a, b) for a, b in zip(low_before, model.policy.low.parameters(), strict=True))
    assert th.equal(term_before, model.policy.high.term_head.weight)
    trained = small_model(variant="hiem")
    low_before = [p.clone() for p in trained.policy.low.parameters()]
    trained.learn(200)
    assert not all(th.equal(a, b) for a, b in zip(low_before, trained.policy.low.parameters(), strict=True))


def test_return_lower_bound_lifts_the_extrinsic_targets() -> None:
    losses = {}
    for bound in (False, True):
        model = small_model(return_lower_bound=bound)
        model.learn(120)
        data = model.replay_buffer.sample(16)
        data = data._replace(returns=th.full_like(data.returns, 5.0))  # above any bootstrapped target
        q = model.policy.high(data.seg, data.depth, data.target)[0].gather(1, data.subgoals.unsqueeze(1)).squeeze(1)
        losses[bound] = (model.compute_losses(data)["high_loss"].item(), F.mse_loss(q, th.full_like(q, 5.0)).item())
    bounded, against_five = losses[True]
    assert bounded == pytest.approx(against_five, rel=1e-5)  # every target is the observed return
    assert losses[False][0] != pytest.approx(losses[False][1], rel=1e-2)  # the paper's targets ignore it


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="hiem-proxy"):
        small_model(variant="hiem-fancy")
    with pytest.raises(ValueError, match="segmentation"):
        HIEM("CnnPolicy", gym.make("CartPole-v1"))

    class NoDepth(FakeObjectSearchEnv):
        def __init__(self) -> None:
            super().__init__()
            self.observation_space = spaces.Dict(
                {k: v for k, v in self.observation_space.spaces.items() if k != "depth"}
            )

    with pytest.raises(ValueError, match="missing"):
        HIEM("CnnPolicy", NoDepth())
    env = FakeObjectSearchEnv()
    del env.success_threshold
    with pytest.raises(ValueError, match="intrinsic_threshold"):
        HIEM("CnnPolicy", env)
    assert HIEM("CnnPolicy", env, intrinsic_threshold=0.3).intrinsic_threshold == 0.3


def test_threshold_defaults_to_env() -> None:
    assert small_model(FakeObjectSearchEnv(success_threshold=0.123)).intrinsic_threshold == pytest.approx(0.123)


def test_threshold_per_label_from_the_env_best_shares() -> None:
    env = FakeObjectSearchEnv()
    best = np.zeros(N_LABELS, dtype=np.float32)
    best[1], best[2] = 0.5, 0.02
    env.label_best_shares = best  # type: ignore[attr-defined]
    model = small_model(env, approach_share=0.2, approach_fraction=0.6)
    thresholds = np.asarray(model.intrinsic_threshold)
    assert thresholds.shape == (N_LABELS,)
    # capped at approach_share, else 0.6 of the best share; labels never seen get the cap
    np.testing.assert_allclose(thresholds[[0, 1, 2]], [0.2, 0.2, 0.012], rtol=1e-6)
    with pytest.raises(ValueError, match="one per label"):
        small_model(FakeObjectSearchEnv(), intrinsic_threshold=np.full(3, 0.1))
    with pytest.raises(ValueError, match=r"\(0, 1\]"):
        small_model(FakeObjectSearchEnv(), intrinsic_threshold=0.0)


# --------------------------------------------------------------------------- acting
def _rollout(model: HIEM, seed: int, steps: int = 40) -> list[int]:
    env = FakeObjectSearchEnv()
    obs, _ = env.reset(seed=seed)
    state, start, actions = None, True, []
    for _ in range(steps):
        action, state = model.predict(obs, state, np.array([start]), deterministic=True)
        actions.append(int(action))
        obs, _, terminated, truncated, _ = env.step(int(action))
        start = terminated or truncated
        if start:
            obs, _ = env.reset()
    return actions


def test_save_load_identical(tmp_path: Any) -> None:
    model = small_model()
    model.learn(300)
    path = tmp_path / "hiem.zip"
    model.save(path)
    loaded = HIEM.load(path, env=FakeObjectSearchEnv())
    assert _rollout(model, 3) == _rollout(loaded, 3)
    for (online_a, target_a), (online_b, target_b) in zip(
        model.policy.network_pairs(), loaded.policy.network_pairs(), strict=True
    ):
        for a, b in zip(
            [*online_a.parameters(), *target_a.parameters()],
            [*online_b.parameters(), *target_b.parameters()],
            strict=True,
        ):
            assert th.equal(a, b)
    for opt_a, opt_b in zip(model.policy.optimizers(), loaded.policy.optimizers(), strict=True):
        sa, sb = opt_a.state_dict()["state"], opt_b.state_dict()["state"]
        assert sa.keys() == sb.keys() and len(sa) > 0
        for k in sa:
            assert th.equal(sa[k]["square_avg"], sb[k]["square_avg"])
    assert (loaded.variant, loaded.intrinsic_threshold) == (model.variant, model.intrinsic_threshold)
    loaded.learn(100)  # training goes on after loading
    bare = HIEM.load(path)  # no env: everything the model needs is in the file
    assert _rollout(model, 3) == _rollout(bare, 3)
    assert bare.intrinsic_threshold == model.intrinsic_threshold


def _as_saved_before_0_1_0(path: Any) -> None:
    """Rewrite a save as HIEM wrote it before buffer_size counted in all: per env, no format key."""
    import json
    import zipfile

    with zipfile.ZipFile(path) as z:
        files = {name: z.read(name) for name in z.namelist()}
    data = json.loads(files["data"])
    data["buffer_size"] //= data["n_envs"]
    del data["buffer_size_counts"]
    files["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(path, "w") as z:
        for name, content in files.items():
            z.writestr(name, content)


def test_an_old_save_keeps_its_per_env_buffer_size(tmp_path: Any) -> None:
    vec_env = make_vec_env(FakeObjectSearchEnv, n_envs=2, seed=0)
    model = small_model(vec_env, buffer_size=300)
    assert model.replay_buffer.buffer_size == 150 and model.buffer_size_counts == "total"
    model.save(tmp_path / "new.zip")
    model.save(tmp_path / "old.zip")
    _as_saved_before_0_1_0(tmp_path / "old.zip")  # buffer_size 150: per env
    for name in ("new", "old"):  # both hold 150 transitions per env once loaded on 2 envs
        loaded = HIEM.load(tmp_path / name, env=vec_env)  # SB3 adds the ".zip"
        assert (loaded.buffer_size, loaded.replay_buffer.buffer_size) == (300, 150), name
        loaded.save(tmp_path / f"{name}_again.zip")  # and it is saved in the new format
        assert HIEM.load(tmp_path / f"{name}_again.zip", env=vec_env).replay_buffer.buffer_size == 150
    # on 4 envs an old save keeps its 150 per env; a new one shares its 300 transitions
    four = make_vec_env(FakeObjectSearchEnv, n_envs=4, seed=0)
    assert HIEM.load(tmp_path / "old.zip", env=four).replay_buffer.buffer_size == 150
    assert HIEM.load(tmp_path / "new.zip", env=four).replay_buffer.buffer_size == 75
    assert HIEM.load(tmp_path / "old.zip").replay_buffer.buffer_size == 150  # no env: the saved n_envs
    # an explicit buffer_size is taken as it is (in all)
    assert HIEM.load(tmp_path / "old.zip", env=vec_env, buffer_size=100).replay_buffer.buffer_size == 50


def test_vec_env_two_envs() -> None:
    vec_env = make_vec_env(FakeObjectSearchEnv, n_envs=2, seed=0)
    model = small_model(vec_env)
    model.learn(400)
    assert model.replay_buffer.n_envs == 2 and model.num_timesteps >= 400
    rewards, lengths = evaluate_policy(
        model, vec_env, n_eval_episodes=4, deterministic=True, return_episode_rewards=True
    )
    # greedy HIEM walks both envs' corridors to the sofa (measured: 4 of 4, in 12 steps each)
    assert rewards == [1.0] * 4 and max(lengths) < 50  # type: ignore[operator]
    obs = vec_env.reset()
    actions, state = model.predict(obs, None, np.ones(2, bool), deterministic=True)
    assert actions.shape == (2,) and state.subgoal.shape == (2,)
    assert model.subgoal_labels(state).shape == (2,)


def test_random_subgoal_deterministic_predict_is_reproducible() -> None:
    model = small_model()
    with th.no_grad():
        model.policy.high.q_head.bias.fill_(-10.0)
        model.policy.high.q_head.bias[model.random_subgoal] = 10.0
    first, second = _rollout(model, 1), _rollout(model, 1)
    assert first == second and len(set(first)) > 1  # random, but reproducibly so


class CapturingWriter(KVWriter):
    def __init__(self) -> None:
        self.records: dict[str, Any] = {}

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        self.records.update(key_values)


def test_logging() -> None:
    model = small_model()
    writer = CapturingWriter()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    model.learn(600, log_interval=1)
    for key in (
        "train/high_loss",
        "train/termination_loss",
        "train/low_loss",
        "train/proxy_loss",
        "rollout/alpha",
        "rollout/exploration_rate",
        "rollout/option_length_mean",
        "rollout/intrinsic_success_rate",
    ):
        assert key in writer.records, key
    freqs = {k: v for k, v in writer.records.items() if k.startswith("subgoals/")}
    assert freqs and set(freqs) <= {"subgoals/sofa", "subgoals/television", "subgoals/random"}


def test_progress_bar() -> None:
    pytest.importorskip("tqdm")
    pytest.importorskip("rich")
    small_model().learn(100, progress_bar=True)


def test_high_level_features_feed_both_heads_and_option_critic() -> None:
    from hiem_sb3 import OptionCritic

    model = small_model()
    high = model.policy.high
    seg = th.rand(3, model.history, model.resolution, model.resolution, model.n_labels)
    depth = th.rand(3, model.history, model.resolution, model.resolution)
    target = th.tensor([5, 6, 7])
    features = high.features(seg, depth, target)
    assert features.shape == (3, model.policy.net_arch)
    q, beta = high(seg, depth, target)
    th.testing.assert_close(q, high.q_head(features))
    th.testing.assert_close(beta, th.sigmoid(high.term_head(features)))
    # OptionCritic uses the same trunk and the same frame processing
    kwargs: dict[str, Any] = {"n_options": model.n_subgoals, "policy_kwargs": {"net_arch": model.policy.net_arch}}
    oc = OptionCritic("CnnPolicy", model.env, **kwargs)
    body = oc.policy.net.body
    body.load_state_dict({k: v for k, v in high.state_dict().items() if not k.startswith("q_head")})
    _, oc_beta, _ = oc.policy.net(seg, depth, target)
    th.testing.assert_close(oc_beta, beta)
    assert model.env is not None
    obs = model.env.reset()
    frame, shares = model._frame(obs)  # type: ignore[arg-type]
    oc_frame, oc_shares = oc._frame(obs)  # type: ignore[arg-type]
    for mine, theirs in zip((*frame, shares), (*oc_frame, oc_shares), strict=True):
        np.testing.assert_array_equal(mine, theirs)


def test_one_backward_gives_each_network_its_own_gradient() -> None:
    """``train`` back-propagates the sum of the losses once: the same gradients as one backward per loss."""
    model = small_model(variant="hiem")
    model.learn(120)
    data = model.replay_buffer.sample(16)
    nets = {"high": ("high_loss", "termination_loss"), "low": ("low_loss",), "proxy": ("proxy_loss",)}

    def grads(joint: bool) -> dict[str, th.Tensor]:
        model.policy.zero_grad(set_to_none=True)
        losses = model.compute_losses(data)
        if joint:
            th.stack(list(losses.values())).sum().backward()
        else:
            for keys in nets.values():
                sum(losses[k] for k in keys).backward()  # type: ignore[union-attr]
        return {n: p.grad.clone() for n, p in model.policy.named_parameters() if p.grad is not None}

    separate, joint = grads(False), grads(True)
    assert separate.keys() == joint.keys() and any(n.startswith("proxy.") for n in joint)
    assert all(th.allclose(separate[n], joint[n], rtol=1e-6, atol=1e-8) for n in joint)


def test_a_frozen_proxy_is_not_computed() -> None:
    model = small_model(variant="hiem")
    model.learn(120)
    data = model.replay_buffer.sample(16)
    assert "proxy_loss" in model.compute_losses(data)
    for param in model.policy.proxy.parameters():
        param.requires_grad_(False)
    assert set(model.compute_losses(data)) == {"high_loss", "termination_loss", "low_loss"}


def test_shared_history_gives_the_losses_of_separate_histories() -> None:
    """The buffer's s and s' are views of one (B, T + 1) stack; the losses equal those of copies."""
    from hiem_sb3.common.buffers import shared_history

    model = small_model(variant="hiem")
    model.learn(120)
    data = model.replay_buffer.sample(16)
    both = shared_history(data.seg, data.next_seg)
    assert both is not None and both.shape[1] == data.seg.shape[1] + 1
    th.testing.assert_close(data.seg[:, 1:], data.next_seg[:, :-1])  # s' is s shifted by a frame
    copies = data._replace(seg=data.seg.clone(), next_seg=data.next_seg.clone())
    assert shared_history(copies.seg, copies.next_seg) is None
    th.manual_seed(0)
    shared = model.compute_losses(data)
    th.manual_seed(0)
    separate = model.compute_losses(copies)
    assert shared.keys() == separate.keys()
    for key in shared:
        th.testing.assert_close(shared[key], separate[key], rtol=1e-5, atol=1e-7)
