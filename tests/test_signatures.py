"""The algorithms' constructors hand every base argument on, and their policies share one base."""

from __future__ import annotations

import inspect
from typing import Any

import gymnasium as gym
import pytest
import torch as th

from hiem_sb3 import HIEM, HindsightDQN, OptionCritic
from hiem_sb3.common.off_policy import ObjectSearchOffPolicyAlgorithm, base_arguments
from hiem_sb3.common.policies import ObjectSearchPolicy
from tests.conftest import tiny_spec

ALGORITHMS = (HIEM, HindsightDQN, OptionCritic)
BASE = {
    name: parameter
    for name, parameter in inspect.signature(ObjectSearchOffPolicyAlgorithm.__init__).parameters.items()
    if parameter.kind is inspect.Parameter.KEYWORD_ONLY
}


def _env() -> gym.Env:
    return gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16, max_episode_steps=20)


def test_the_base_takes_its_arguments_by_keyword_only() -> None:
    assert list(BASE) == list(base_arguments({name: None for name in [*BASE, "variant", "n_options"]}))
    with pytest.raises(TypeError):
        ObjectSearchOffPolicyAlgorithm("CnnPolicy", _env(), 1e-4)  # type: ignore[misc]


@pytest.mark.parametrize("cls", ALGORITHMS, ids=lambda cls: cls.__name__)
def test_each_algorithm_takes_every_base_argument_and_hands_it_on(cls: type) -> None:
    own = inspect.signature(cls.__init__).parameters
    assert set(BASE) <= set(own)
    # values none of the defaults has: each must reach the model through base_arguments(locals())
    settings: dict[str, Any] = {
        "learning_rate": 3e-4,
        "buffer_size": 777,
        "learning_starts": 11,
        "batch_size": 13,
        "tau": 0.5,
        "gamma": 0.8,
        "train_freq": 7,
        "gradient_steps": 3,
        "stats_window_size": 17,
        "policy_kwargs": {"net_arch": 16},
        "verbose": 0,
        "seed": 5,
    }
    model = cls("CnnPolicy", _env(), **settings)
    assert model.learning_rate == 3e-4 and model.buffer_size == 777 and model.learning_starts == 11
    assert model.batch_size == 13 and model.tau == 0.5 and model.gamma == 0.8 and model.seed == 5
    assert model.train_freq.frequency == 7 and model.gradient_steps == 3
    assert model._stats_window_size == 17 and model.policy.net_arch == 16


@pytest.mark.parametrize(
    ("cls", "optimizer", "defaults", "names"),
    [
        (HIEM, th.optim.RMSprop, {"foreach": True}, "HIEM.predict"),
        (HindsightDQN, th.optim.Adam, {"eps": 1.5e-4}, "HindsightDQN.predict"),
        (OptionCritic, th.optim.RMSprop, {"foreach": True}, "OptionCritic.predict"),
    ],
    ids=lambda value: getattr(value, "__name__", None),
)
def test_policies_share_the_base(cls: type, optimizer: type, defaults: dict[str, Any], names: str) -> None:
    kwargs = {"net_arch": 16, "optimizer_class": optimizer}
    model = cls("CnnPolicy", _env(), policy_kwargs=kwargs)
    policy = model.policy
    assert isinstance(policy, ObjectSearchPolicy)
    assert policy.optimizer_kwargs == defaults  # the class's default arguments of that optimiser
    assert policy.optimizer.defaults["lr"] == model.lr_schedule(1)
    params = policy._get_constructor_parameters()
    assert (params["net_arch"], params["optimizer_class"], params["optimizer_kwargs"]) == (16, optimizer, defaults)
    targets = [p for name, p in policy.named_parameters() if name.split(".")[0].endswith("_target")]
    assert targets and not any(p.requires_grad for p in targets)  # target copies get no gradient
    with pytest.raises(NotImplementedError, match=names):
        policy.forward({})


@pytest.mark.parametrize("cls", ALGORITHMS, ids=lambda cls: cls.__name__)
def test_a_policy_saved_alone_loads_back(cls: type, tmp_path: Any) -> None:
    model = cls("CnnPolicy", _env(), policy_kwargs={"net_arch": 16}, seed=3)
    policy = model.policy
    with th.no_grad():  # weights no fresh policy has, so that a load that rebuilt without loading would fail
        for p in policy.parameters():
            p.add_(1.0)
    policy.save(tmp_path / "policy.pt")
    loaded = type(policy).load(tmp_path / "policy.pt")
    assert type(loaded) is type(policy) and loaded.net_arch == 16
    saved, back = policy.state_dict(), loaded.state_dict()
    assert saved.keys() == back.keys()
    assert all(th.equal(saved[name], back[name]) for name in saved)
