"""Staged training: parts copied from a saved model, frozen parts untouched by learn, save/load."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch

from hiem_sb3 import HIEM

from .conftest import tiny_spec

KW = {"learning_starts": 20, "train_freq": 2, "buffer_size": 300, "policy_kwargs": {"net_arch": 16}}


def _state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.state_dict().items()}


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def env():
    env = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16)
    yield env
    env.close()


@pytest.fixture(scope="module")
def hdqn_path(env, tmp_path_factory):
    model = HIEM("CnnPolicy", env, variant="h-dqn", seed=1, **KW)
    model.learn(150)
    path = tmp_path_factory.mktemp("stage") / "hdqn.zip"
    model.save(path)
    return path


def test_parts_are_copied_and_frozen_parts_do_not_learn(env, hdqn_path, tmp_path):
    source = HIEM.load(hdqn_path)
    model = HIEM("CnnPolicy", env, seed=2, **KW)
    fresh_low = _state(model.policy.low)
    model.init_from(hdqn_path, parts=("high", "proxy"), freeze=("proxy",))
    for part in ("high", "proxy", "high_target", "proxy_target"):
        assert _same(_state(getattr(model.policy, part)), _state(getattr(source.policy, part.removesuffix("_target"))))
    assert _same(_state(model.policy.low), fresh_low)  # not asked for: left as built
    model.learn(200)
    assert _same(_state(model.policy.proxy), _state(source.policy.proxy))
    assert not _same(_state(model.policy.high), _state(source.policy.high))
    assert not _same(_state(model.policy.low), fresh_low)

    model.save(tmp_path / "hiem.zip")
    loaded = HIEM.load(tmp_path / "hiem.zip", env=env)
    assert loaded.frozen_parts == ("proxy",)
    assert not any(p.requires_grad for p in loaded.policy.proxy.parameters())
    assert all(p.requires_grad for p in loaded.policy.high.parameters())
    loaded.learn(100)
    assert _same(_state(loaded.policy.proxy), _state(source.policy.proxy))


def test_a_piece_of_a_network_can_be_left_out(env, hdqn_path):
    source = HIEM.load(hdqn_path)
    model = HIEM("CnnPolicy", env, seed=3, **KW)
    head = _state(model.policy.high.term_head)
    # the authors' HIEM stage: the h-DQN's high-level Q, a fresh termination head
    model.init_from(source, parts=("high.reduce", "high.seg_fc", "high.depth_fc", "high.target_fc", "high.fusion"))
    model.init_from(source, parts=("high.q_head",))
    assert _same(_state(model.policy.high.term_head), head)
    assert _same(_state(model.policy.high.q_head), _state(source.policy.high.q_head))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"parts": ("hihg",)}, r"unknown part 'hihg' of HIEMPolicy: 'hihg' is not one of .*high.*proxy"),
        ({"parts": ("high.nope",)}, r"unknown part 'high.nope'"),
        ({"parts": (), "freeze": ("lwo",)}, r"unknown part 'lwo'"),
    ],
)
def test_bad_parts_are_refused_before_anything_changes(env, hdqn_path, kwargs, message):
    model = HIEM("CnnPolicy", env, seed=4, **KW)
    before = _state(model.policy)
    with pytest.raises(ValueError, match=message):
        model.init_from(hdqn_path, **kwargs)
    assert _same(_state(model.policy), before) and model.frozen_parts == ()


def test_a_source_of_other_sizes_or_missing_is_a_clear_error(env, hdqn_path, tmp_path):
    model = HIEM("CnnPolicy", env, seed=5, **{**KW, "policy_kwargs": {"net_arch": 8}})
    with pytest.raises(ValueError, match=r"part 'high' does not fit this model"):
        model.init_from(hdqn_path, parts=("high",))
    with pytest.raises(FileNotFoundError, match="no saved model"):
        model.init_from(tmp_path / "missing.zip", parts=("high",))


@pytest.mark.parametrize("carried", [False, True])
def test_the_optimiser_state_of_the_copied_parts_comes_along_if_asked(env, hdqn_path, carried):
    # the authors' restore brought RMSProp's running averages along with the weights
    source = HIEM.load(hdqn_path)
    held = {id(p): s["square_avg"].clone() for p, s in source.policy.optimizer_high.state.items()}
    parts = ("high.reduce", "high.seg_fc", "high.depth_fc", "high.target_fc", "high.fusion", "high.q_head")
    model = HIEM("CnnPolicy", env, seed=2, **KW).init_from(hdqn_path, parts=parts, optimizer_state=carried)
    optimizer = model.policy.optimizer_high
    copied = [p for name, p in model.policy.high.named_parameters() if not name.startswith("term_head")]
    sources = [p for name, p in source.policy.high.named_parameters() if not name.startswith("term_head")]
    assert all(torch.count_nonzero(held[id(p)]) > 0 for p in sources), "the source's averages are not all zeros"
    for p in model.policy.high.term_head.parameters():
        assert p not in optimizer.state, "the termination head was not copied: it starts afresh"
    before = [held[id(p)] for p in sources]
    source_steps = float(source.policy.optimizer_high.state[sources[0]]["step"])
    model.learn(model.learning_starts + 2 * model.train_freq.frequency)
    for p, average in zip(copied, before, strict=True):
        now = optimizer.state[p]["square_avg"]
        if carried:  # RMSprop: alpha * the carried average + (1 - alpha) g^2, at least the former
            assert torch.all(now >= optimizer.defaults["alpha"] ** 2 * average * (1 - 1e-6))
        assert float(optimizer.state[p]["step"]) == model._n_updates + (source_steps if carried else 0.0)
