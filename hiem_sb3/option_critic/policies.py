"""Policy of the Option-Critic baseline: HIEM's high-level trunk with option-critic heads."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from hiem_sb3.common.networks import HighLevelNetwork
from hiem_sb3.common.optim import FlatRMSprop
from hiem_sb3.common.policies import ObjectSearchPolicy
from hiem_sb3.common.subgoals import HISTORY_LENGTH


class OptionCriticNetwork(nn.Module):
    """Shared body, then Q(s, .) over options, sigmoid terminations and per-option softmax policies.

    The body is HIEM's high-level trunk (:class:`hiem_sb3.hiem.policies.HighLevelNetwork`: a 1x1
    convolution over the label maps, separate segmentation / depth / target layers, fusion), read
    through its public ``features``; its termination head, one sigmoid unit per option, is the
    option-critic's beta(s, .). The body's own Q head is unused (replaced by the identity so that
    it holds no parameters); Q over options is :attr:`q_head`.

    :param n_labels: number of segmentation labels (= size of the target one-hot)
    :param n_options: number of options
    :param n_actions: number of atomic actions
    :param resolution: side of the downsampled maps
    :param history: number of stacked frames
    :param hidden: units of every fully connected layer
    """

    def __init__(
        self, n_labels: int, n_options: int, n_actions: int, resolution: int, history: int, hidden: int
    ) -> None:
        super().__init__()
        self.n_options = n_options
        self.n_actions = n_actions
        self.body = HighLevelNetwork(n_labels, n_options, resolution, history, hidden)
        self.body.q_head = nn.Identity()  # type: ignore[assignment]  # unused: no parameters
        self.q_head = nn.Linear(hidden, n_options)
        self.policy_head = nn.Linear(hidden, n_options * n_actions)

    def forward(self, seg: th.Tensor, depth: th.Tensor, target: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """:return: Q over options ``(B, K)``, terminations ``(B, K)``, intra-option logits ``(B, K, A)``"""
        features = self.body.features(seg, depth, target)
        beta = self.body.termination(features)
        logits = self.policy_head(features).view(-1, self.n_options, self.n_actions)
        return self.q_head(features), beta, logits


class OptionCriticPolicy(ObjectSearchPolicy):
    """The option-critic network and its target copy (the critic's Q'), with one optimiser.

    Inputs are the downsampled, stacked maps built by :class:`hiem_sb3.OptionCritic` (the same as
    HIEM's), not raw observations: acting needs the running option, so use
    ``OptionCritic.predict`` rather than ``policy.predict``.

    :param observation_space: the ``ObjectSearch-v0`` Dict observation space
    :param action_space: Discrete atomic actions
    :param lr_schedule: learning rate schedule
    :param n_options: number of options (4 in the paper's OC row)
    :param net_arch: units of each fully connected layer (256, as HIEM)
    :param resolution: side of the downsampled segmentation/depth maps (10, as HIEM)
    :param history: number of stacked frames (4, as HIEM)
    :param optimizer_class: optimiser class (RMSprop on flat buffers:
        :class:`~hiem_sb3.common.optim.FlatRMSprop`)
    :param optimizer_kwargs: extra optimiser arguments (None with RMSprop: ``foreach=True``)
    """

    optimizer_defaults: ClassVar[dict[type[th.optim.Optimizer], dict[str, Any]]] = {th.optim.RMSprop: {"foreach": True}}
    acts_through: ClassVar[str] = "OptionCritic.predict, which carries the option"

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        n_options: int = 4,
        net_arch: int = 256,
        resolution: int = 10,
        history: int = HISTORY_LENGTH,
        optimizer_class: type[th.optim.Optimizer] = FlatRMSprop,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            observation_space, action_space, net_arch, resolution, history, optimizer_class, optimizer_kwargs
        )
        if n_options < 1:
            raise ValueError(f"n_options must be >= 1, got {n_options}")
        self.n_options = int(n_options)
        args = (self.n_labels, self.n_options, self.n_actions, resolution, history, net_arch)
        self.net = OptionCriticNetwork(*args)
        self.net_target = OptionCriticNetwork(*args)
        self.start_target(self.net, self.net_target)
        self.optimizer = self.make_optimizer(self.net, lr_schedule)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(n_options=self.n_options)
        return data


CnnPolicy = OptionCriticPolicy
MlpPolicy = OptionCriticPolicy
MultiInputPolicy = OptionCriticPolicy
