"""HIEM's fidelity choices (issue 11): the authors' behaviour by default, ours selectable."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch as th

from hiem_sb3.hiem import fused
from hiem_sb3.hiem import losses as losses_module
from hiem_sb3.hiem.hiem import head_termination_loss
from tests.test_hiem import SOFA, TV, FakeObjectSearchEnv, small_model


class FlickeringTV(FakeObjectSearchEnv):
    """The fake corridor, but the TV in the corner is in view only on every third step."""

    def _obs(self) -> dict[str, Any]:
        obs = super()._obs()
        if self.steps % 3:
            obs["segmentation"][:2, :2] = 1  # wall where the TV was
        return obs


def _collect(model: Any, steps: int = 300) -> Any:
    """Act with the policy (no warm-up, no update) and return the replay buffer."""
    model.learning_starts = 0
    model.gradient_steps = 0
    model.learn(steps)
    return model.replay_buffer


def test_defaults_are_the_authors() -> None:
    model = small_model()
    assert model.option_end == "invalid"
    assert model.proxy_terminal == "reached"
    assert model.termination_update == "head"
    assert model.beta_next_from == "target"
    assert model.low_random_rows is False
    assert model.alpha_fraction is None and model.exploration_fraction is None  # episode schedules
    assert model.high_exploration_rate == 0.1 and model.proxy_exploration_rate == 0.1


# ----------------------------------------------------------------------------- option ends
def test_option_ends_on_invalidity_not_on_leaving_the_frame() -> None:
    model = small_model()
    k_tv = model.subgoal_label_ids.index(TV)
    shares = np.zeros((3, model.n_labels), dtype=np.float32)  # the TV is in no current frame
    visible = np.zeros((3, 4, model.n_labels), dtype=bool)
    visible[0, 1, TV] = True  # env 0 saw it two frames ago
    visible[2, 3, TV] = True  # env 2 sees it now with a share too small to count (not in shares)
    subgoal = np.full(3, k_tv)
    steps = np.ones(3, dtype=np.int64)
    _, lost, forced = model._forced_end(shares, subgoal, steps, visible)
    np.testing.assert_array_equal(lost, [False, True, False])  # only env 1 lost it from all 4 frames
    np.testing.assert_array_equal(forced, lost)
    model.option_end = "lost"
    _, lost, _ = model._forced_end(shares, subgoal, steps, visible)
    np.testing.assert_array_equal(lost, [True, True, True])


def test_option_end_never_ends_an_option_only_when_reached_or_capped() -> None:
    # the authors' h-DQN and HIEM-term code: a sub-goal out of sight does not end its option
    model = small_model(variant="h-dqn", option_end="never")
    k_tv = model.subgoal_label_ids.index(TV)
    shares = np.zeros((3, model.n_labels), dtype=np.float32)  # the TV is in no frame at all
    shares[2, TV] = 1.0  # but env 2 fills its view with it
    visible = np.zeros((3, 4, model.n_labels), dtype=bool)
    visible[2, :, TV] = True
    subgoal = np.full(3, k_tv)
    steps = np.array([1, model.max_option_steps, 1])
    reached, lost, forced = model._forced_end(shares, subgoal, steps, visible)
    np.testing.assert_array_equal(lost, [False, False, False])
    np.testing.assert_array_equal(reached, [False, False, True])
    np.testing.assert_array_equal(forced, [False, True, True])  # env 1 capped, env 2 reached


@pytest.mark.parametrize("fixed", [0.0, 1.0])
def test_without_a_head_the_targets_take_the_fixed_termination(fixed: float, monkeypatch: pytest.MonkeyPatch) -> None:
    # 0: the paper's term = 0 (U bootstraps the running option); 1: the authors' h-DQN code (U = V'(s'))
    model = small_model(variant="h-dqn", fixed_termination=fixed)
    data = _batch(model)
    with th.no_grad():  # the target head says 0.5 everywhere: it must not be read
        model.policy.high_target.term_head.weight.zero_()
        model.policy.high_target.term_head.bias.zero_()
    seen: list[tuple[th.Tensor, th.Tensor]] = []
    original = losses_module.high_level_target

    def spy(*args: Any, **kwargs: Any) -> Any:
        out = original(*args, **kwargs)
        seen.append((args[2], out[0]))
        return out

    monkeypatch.setattr(losses_module, "high_level_target", spy)
    model.compute_losses(data)
    beta, target_r = seen[-1]
    assert th.equal(beta, th.full_like(beta, fixed))
    with th.no_grad():
        q_t, _ = model.policy.high_target(data.next_seg, data.next_depth, data.target)
        q_o, _ = model.policy.high(data.next_seg, data.next_depth, data.target)
    rows = th.arange(len(data.subgoals))
    best = q_o.masked_fill(~data.next_valid, -th.inf).argmax(1)
    running = q_t[rows, data.subgoals]
    if fixed == 1.0:  # every row: r + gamma (1 - done) Q'(s', the best valid sub-goal)
        u = q_t[rows, best]
    else:  # the running option's value, but where its option ended anyway or its sub-goal is gone
        ended = (data.forced_ends > 0.5) | ~data.next_valid[rows, data.subgoals]
        u = th.where(ended, q_t[rows, best], running)
        assert (~ended).any() and not th.allclose(running, q_t[rows, best])
    expected = data.extrinsic_rewards + model.gamma * (1 - data.dones) * u
    assert th.allclose(target_r, expected, atol=1e-6)


@pytest.mark.parametrize("beta_forced", ["ends", "invalid"])
def test_where_beta_is_forced_to_one(beta_forced: str, monkeypatch: pytest.MonkeyPatch) -> None:
    # "ends": wherever the option ended on its own; "invalid": only where its sub-goal is gone (the authors')
    model = small_model(beta_forced=beta_forced)
    data = _batch(model)
    data = data._replace(forced_ends=th.ones_like(data.forced_ends))  # every row ended on its own
    with th.no_grad():  # the target head never terminates
        model.policy.high_target.term_head.weight.zero_()
        model.policy.high_target.term_head.bias.fill_(-30.0)
    seen: list[th.Tensor] = []
    original = losses_module.high_level_target

    def spy(*args: Any, **kwargs: Any) -> Any:
        out = original(*args, **kwargs)
        seen.append(out[1])  # U
        return out

    monkeypatch.setattr(losses_module, "high_level_target", spy)
    autograd_loss = model.compute_losses(data)["high_loss"]
    # the hand-written update computes the same targets (its loss, on the same batch and weights)
    by_hand, _ = fused.gradient_step(model, data)
    assert th.allclose(by_hand["high_loss"], autograd_loss.detach(), rtol=1e-5)
    with th.no_grad():
        q_t, _ = model.policy.high_target(data.next_seg, data.next_depth, data.target)
        q_o, _ = model.policy.high(data.next_seg, data.next_depth, data.target)
    rows = th.arange(len(data.subgoals))
    best = q_t[rows, q_o.masked_fill(~data.next_valid, -th.inf).argmax(1)]
    running = q_t[rows, data.subgoals]
    valid = data.next_valid[rows, data.subgoals]
    assert valid.any() and not th.allclose(best[valid], running[valid])
    expected = best if beta_forced == "ends" else th.where(valid, running, best)
    assert th.allclose(seen[-1], expected, atol=1e-6)


def _tv_rows(buffer: Any, model: Any) -> tuple[np.ndarray, np.ndarray]:
    n = buffer.buffer_size if buffer.full else buffer.pos
    k_tv = model.subgoal_label_ids.index(TV)
    rows = buffer.subgoals[:n, 0] == k_tv
    return rows, n


def test_options_last_longer_with_the_authors_option_end() -> None:
    lengths = {}
    for option_end in ("invalid", "lost"):
        model = small_model(FlickeringTV(), option_end=option_end, variant="h-dqn")
        with th.no_grad():  # the high level always wants the TV
            model.policy.high.q_head.bias.fill_(0.0)
            model.policy.high.q_head.bias[model.subgoal_label_ids.index(TV)] = 100.0
        model.high_exploration_rate = 0.0
        buffer = _collect(model)
        rows, n = _tv_rows(buffer, model)
        assert rows.sum() > 50
        lengths[option_end] = float(np.mean(buffer.forced_ends[:n, 0][rows]))  # share of steps ending it
    assert lengths["lost"] > lengths["invalid"]


@pytest.mark.parametrize("proxy_terminal", ["reached", "reached_or_lost"])
def test_proxy_terminal_only_on_reach(proxy_terminal: str) -> None:
    model = small_model(FlickeringTV(), option_end="lost", proxy_terminal=proxy_terminal, variant="h-dqn")
    with th.no_grad():
        model.policy.high.q_head.bias.fill_(0.0)
        model.policy.high.q_head.bias[model.subgoal_label_ids.index(TV)] = 100.0
    model.high_exploration_rate = 0.0
    buffer = _collect(model)
    rows, n = _tv_rows(buffer, model)
    reached = buffer.intrinsic_rewards[:n, 0] > 0
    ended = (buffer.dones[:n, 0] > 0) & (buffer.timeouts[:n, 0] == 0)  # time-outs are not terminal
    lost = rows & buffer.forced_ends[:n, 0] & ~reached
    assert lost.sum() > 10  # the flickering TV is lost often
    proxy_dones = buffer.proxy_dones[:n, 0]
    if proxy_terminal == "reached":
        np.testing.assert_array_equal(proxy_dones, reached | ended)
    else:
        assert proxy_dones[lost].all()


# ----------------------------------------------------------------------------- losses
def _batch(model: Any) -> Any:
    model.learning_starts = 10**9
    model.learn(200)
    return model.replay_buffer.sample(32)


def test_head_termination_loss_form() -> None:
    q = th.tensor([[1.0, 2.0, 0.0], [3.0, 1.0, 5.0]])
    valid = th.tensor([[True, True, False], [True, True, False]])
    beta = th.tensor([[0.2, 0.5, 0.5], [0.7, 0.5, 0.5]], requires_grad=True)
    subgoals = th.tensor([0, 0])
    # row 0: f = 1 - 2 + 0.5 = -0.5 -> (1 - 0.2) * 0.5; row 1: f = 3 - 3 + 0.5 = 0.5 -> 0.7 * 0.5
    loss = head_termination_loss(beta, q, subgoals, valid, th.ones(2), margin=0.5)
    assert loss.item() == pytest.approx((0.8 * 0.5 + 0.7 * 0.5) / 2)
    loss.backward()
    assert beta.grad is not None
    assert beta.grad[0, 0] < 0 < beta.grad[1, 0]  # switch where continuing is worse, else continue


@pytest.mark.parametrize("update", ["head", "trunk"])
def test_termination_updates_only_the_head(update: str) -> None:
    model = small_model(termination_update=update)
    data = _batch(model)
    model.policy.high.zero_grad()
    model.compute_losses(data)["termination_loss"].backward()
    head_grad = model.policy.high.term_head.weight.grad
    trunk_grad = model.policy.high.fusion[0].weight.grad
    assert head_grad is not None and head_grad.abs().sum() > 0
    if update == "head":
        assert trunk_grad is None or trunk_grad.abs().sum() == 0
    else:
        assert trunk_grad is not None and trunk_grad.abs().sum() > 0


@pytest.mark.parametrize("source", ["target", "online"])
def test_beta_next_from(source: str, monkeypatch: pytest.MonkeyPatch) -> None:
    model = small_model(beta_next_from=source)
    data = _batch(model)  # before the heads are set: collecting copies the online nets to the targets
    with th.no_grad():  # online beta ~ 0, target beta ~ 1
        model.policy.high.term_head.weight.zero_()
        model.policy.high.term_head.bias.fill_(-20.0)
        model.policy.high_target.term_head.weight.zero_()
        model.policy.high_target.term_head.bias.fill_(20.0)
    seen: list[th.Tensor] = []
    original = losses_module.high_level_target

    def spy(*args: Any, **kwargs: Any) -> Any:
        seen.append(args[2])
        return original(*args, **kwargs)

    monkeypatch.setattr(losses_module, "high_level_target", spy)  # batch_target's
    model.compute_losses(data)
    expected = 1.0 if source == "target" else 0.0
    assert th.allclose(seen[-1], th.full_like(seen[-1], expected), atol=1e-6)


@pytest.mark.parametrize("keep", [False, True])
def test_random_rows_left_out_of_the_extrinsic_low_level(keep: bool) -> None:
    model = small_model(low_random_rows=keep)
    data = _batch(model)
    all_random = data._replace(subgoals=th.full_like(data.subgoals, model.random_subgoal))
    loss = model.compute_losses(all_random)["low_loss"]
    if keep:
        assert loss.item() > 0
    else:
        assert loss.item() == 0.0
    mixed = model.compute_losses(data)["low_loss"]
    assert mixed.item() > 0


# ----------------------------------------------------------------------------- schedules
def test_episode_schedules() -> None:
    model = small_model(alpha_warmup_episodes=100, alpha_decay_episodes=10_000, exploration_decay_episodes=10_000)
    assert model._alpha_at_episode(0) == 1.0 and model._alpha_at_episode(100) == 1.0
    assert model._alpha_at_episode(5_100) == pytest.approx(0.5)
    assert model._alpha_at_episode(20_000) == 0.0
    assert model._epsilon_at_episode(0) == 1.0
    assert model._epsilon_at_episode(5_000) == pytest.approx(0.55)
    assert model._epsilon_at_episode(10_000) == pytest.approx(0.1)


def test_schedules_count_episodes_or_steps() -> None:
    by_episodes = small_model(alpha_warmup_episodes=2, alpha_decay_episodes=1_000, exploration_decay_episodes=1_000)
    _collect(by_episodes, 400)
    episodes = by_episodes._n_episodes
    assert episodes >= 8  # the fake env's episodes are at most 50 steps
    assert by_episodes.alpha == pytest.approx(1.0 - (episodes - 2) / 1_000)
    assert by_episodes.exploration_rate == pytest.approx(1.0 - 0.9 * episodes / 1_000)
    by_steps = small_model(alpha_fraction=0.5, exploration_fraction=0.5)
    _collect(by_steps, 400)
    assert by_steps.alpha == 0.0 and by_steps.exploration_rate == pytest.approx(0.1)


# ----------------------------------------------------------------------------- exploration per level
@pytest.mark.parametrize("per_level", [True, False])
def test_exploration_rate_per_level(per_level: bool) -> None:
    rates = {"high_exploration_rate": 0.0, "proxy_exploration_rate": 0.0} if per_level else {}
    if not per_level:
        rates = {"high_exploration_rate": None, "proxy_exploration_rate": None}
    model = small_model(  # epsilon stays 1 throughout
        variant="hiem-low", exploration_fraction=1.0, exploration_initial_eps=1.0, exploration_final_eps=1.0, **rates
    )
    k_sofa = model.subgoal_label_ids.index(SOFA)
    with th.no_grad():  # the high level wants the sofa, the proxy wants to move forward
        model.policy.high.q_head.bias.fill_(0.0)
        model.policy.high.q_head.bias[k_sofa] = 100.0
        model.policy.proxy.q_head.bias.fill_(0.0)
        model.policy.proxy.q_head.bias[0] = 100.0
    _collect(model, 200)
    assert model.exploration_rate == pytest.approx(1.0)  # the scheduled epsilon is still 1
    n = model.replay_buffer.pos
    subgoals = model.replay_buffer.subgoals[:n, 0]
    actions = model.replay_buffer.actions[:n, 0]
    if per_level:  # epsilon 1 is the extrinsic low level's only: high and proxy act greedily
        assert np.all(subgoals == k_sofa) and np.all(actions == 0)
    else:
        assert np.mean(subgoals != k_sofa) > 0.2 and np.mean(actions != 0) > 0.5


@pytest.mark.parametrize("exclude", [False, True])
def test_reached_subgoals_are_not_valid_when_excluded(exclude: bool) -> None:
    # every visible object counts as reached at a share of 0.01 (the TV covers 0.016)
    model = small_model(intrinsic_threshold=0.01, exclude_reached=exclude)
    k_tv = model.subgoal_label_ids.index(TV)
    with th.no_grad():
        model.policy.high.q_head.bias.fill_(0.0)
        model.policy.high.q_head.bias[k_tv] = 100.0
    env = FakeObjectSearchEnv()
    obs, _ = env.reset(seed=0)
    _, state = model.predict(obs, None, np.array([True]), deterministic=True)
    assert model._last_valid[0, k_tv] is np.False_ if exclude else model._last_valid[0, k_tv]
    assert int(state.subgoal[0]) == (model.random_subgoal if exclude else k_tv)


def test_bad_fidelity_arguments() -> None:
    for kwargs in (
        {"option_end": "sometimes"},
        {"proxy_terminal": "lost"},
        {"termination_update": "all"},
        {"beta_next_from": "average"},
        {"beta_forced": "never"},
    ):
        with pytest.raises(ValueError, match="valid choices"):
            small_model(**kwargs)
    with pytest.raises(ValueError, match="high_exploration_rate"):
        small_model(high_exploration_rate=1.5)
    with pytest.raises(ValueError, match="alpha_decay_episodes"):
        small_model(alpha_decay_episodes=-1)
    with pytest.raises(ValueError, match="fixed_termination"):
        small_model(fixed_termination=2.0)
