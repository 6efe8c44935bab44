"""Shared fixtures: small scenes that build in well under a second."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch as th

import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)
from hiem_envs.scenes.layout import single_room
from hiem_envs.scenes.spec import SceneSpec


def tiny_spec() -> SceneSpec:
    """A 2.0 x 1.6 m room with a television against the east wall and a plant in a corner."""
    return single_room(
        (2.0, 1.6),
        [("television", 1.75, 0.8, 2), ("tv_stand", 1.75, 0.8, 2), ("plant", 0.3, 0.3, 0)],
        ["television", "plant"],
        name="tiny",
    )


@pytest.fixture()
def tiny_env():
    env = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16)
    yield env
    env.close()


@pytest.fixture(scope="module")
def studio_env():
    env = gym.make("ObjectSearch-v0", scene="studio")
    yield env
    env.close()


@pytest.fixture()
def one_thread():
    """One torch thread for the test, then the previous setting back."""
    previous = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(previous)
