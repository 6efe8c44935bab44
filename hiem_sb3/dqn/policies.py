"""Policy of :class:`~hiem_sb3.dqn.HindsightDQN`: HIEM's high-level trunk with a Q head over actions."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from hiem_sb3.common.networks import HighLevelNetwork
from hiem_sb3.common.policies import ObjectSearchPolicy
from hiem_sb3.common.subgoals import HISTORY_LENGTH


class QNetwork(nn.Module):
    """Q(s, g, .) over atomic actions on HIEM's high-level trunk (the DQN row's network).

    The trunk is :class:`~hiem_sb3.common.networks.HighLevelNetwork` (a 1x1 convolution over the
    label maps, separate segmentation / depth / target layers, fusion), whose Q head gives one value
    per action: exactly SB3's DQN with :class:`~hiem_sb3.HIEMTrunkExtractor` and ``net_arch=[]``.
    ``dueling=True`` adds a state-value unit, Q = V + A - mean(A) (Wang et al. 2016).

    :param n_labels: number of segmentation labels (= size of the target one-hot)
    :param n_actions: number of atomic actions
    :param resolution: side of the downsampled maps
    :param history: number of stacked frames
    :param hidden: units of every fully connected layer
    :param dueling: dueling heads
    """

    def __init__(
        self, n_labels: int, n_actions: int, resolution: int, history: int, hidden: int, dueling: bool = False
    ) -> None:
        super().__init__()
        self.trunk = HighLevelNetwork(n_labels, n_actions, resolution, history, hidden)
        self.trunk.term_head = nn.Identity()  # type: ignore[assignment]  # unused: no parameters
        self.dueling = dueling
        self.value_head = nn.Linear(hidden, 1) if dueling else None

    def forward(self, seg: th.Tensor, depth: th.Tensor, target: th.Tensor) -> th.Tensor:
        """:return: ``(B, n_actions)`` action values

        :param seg: ``(B, T, r, r, L)`` label maps in [0, 1]
        :param depth: ``(B, T, r, r)`` depth maps in [0, 1]
        :param target: ``(B,)`` target label ids
        """
        features = self.trunk.features(seg, depth, target)
        q = self.trunk.q_head(features)
        if self.value_head is not None:
            q = self.value_head(features) + q - q.mean(dim=1, keepdim=True)
        return q


class HindsightDQNPolicy(ObjectSearchPolicy):
    """The Q network and its target copy, with one optimiser.

    Inputs are the downsampled, stacked maps that :class:`~hiem_sb3.dqn.HindsightDQN` builds (as
    HIEM's), not raw observations: acting needs the frame history, so use
    ``HindsightDQN.predict`` rather than ``policy.predict``.

    :param observation_space: the ``ObjectSearch-v0`` Dict observation space
    :param action_space: Discrete atomic actions
    :param lr_schedule: learning rate schedule
    :param net_arch: units of each fully connected layer
    :param resolution: side of the downsampled segmentation/depth maps (10, as HIEM)
    :param history: number of stacked frames (4, as HIEM)
    :param dueling: dueling heads (:class:`QNetwork`)
    :param optimizer_class: optimiser class (Adam)
    :param optimizer_kwargs: extra optimiser arguments (None with Adam: ``eps=1.5e-4``, as Rainbow's)
    """

    optimizer_defaults: ClassVar[dict[type[th.optim.Optimizer], dict[str, Any]]] = {th.optim.Adam: {"eps": 1.5e-4}}
    acts_through: ClassVar[str] = "HindsightDQN.predict, which carries the history"

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        net_arch: int = 128,
        resolution: int = 10,
        history: int = HISTORY_LENGTH,
        dueling: bool = False,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            observation_space, action_space, net_arch, resolution, history, optimizer_class, optimizer_kwargs
        )
        for name, value in (("net_arch", net_arch), ("resolution", resolution), ("history", history)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"HindsightDQNPolicy: {name} must be an int >= 1, got {value!r}")
        self.dueling = bool(dueling)
        args = (self.n_labels, self.n_actions, resolution, history, net_arch, self.dueling)
        self.q_net = QNetwork(*args)
        self.q_net_target = QNetwork(*args)
        self.start_target(self.q_net, self.q_net_target)
        self.optimizer = self.make_optimizer(self.q_net, lr_schedule)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(dueling=self.dueling)
        return data


CnnPolicy = HindsightDQNPolicy
MlpPolicy = HindsightDQNPolicy
MultiInputPolicy = HindsightDQNPolicy

__all__ = ["CnnPolicy", "HindsightDQNPolicy", "MlpPolicy", "MultiInputPolicy", "QNetwork"]
