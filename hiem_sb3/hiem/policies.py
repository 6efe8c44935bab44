"""Policy of HIEM: the four approximators of section III-D of the paper, with target networks."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from hiem_sb3.common.networks import (  # noqa: F401  (re-exported: the shared pieces' old home)
    OBS_KEYS,
    HighLevelNetwork,
    LowLevelNetwork,
    check_object_search_space,
    masked_argmax,
    masked_max,
)
from hiem_sb3.common.optim import FlatRMSprop
from hiem_sb3.common.policies import ObjectSearchPolicy
from hiem_sb3.common.subgoals import HISTORY_LENGTH, default_subgoal_label_ids


class HIEMPolicy(ObjectSearchPolicy):
    """The networks of HIEM: high-level Q_h^e + termination, extrinsic Q_l^e, proxy Q_l^i, and targets.

    Inputs are the downsampled, stacked maps built by :class:`hiem_sb3.HIEM` (see
    ``hiem_sb3.common.subgoals``), not raw observations: acting needs the hierarchy state, so
    use ``HIEM.predict`` rather than ``policy.predict``.

    :param observation_space: the ``ObjectSearch-v0`` Dict observation space
    :param action_space: Discrete atomic actions
    :param lr_schedule: learning rate schedule (constant in the paper)
    :param net_arch: units of each fully connected layer (256 in the paper)
    :param resolution: side of the downsampled segmentation/depth maps (10 in the authors' code)
    :param history: number of stacked frames (4)
    :param subgoal_label_ids: label ids that may be sub-goals (default: the catalogue's)
    :param optimizer_class: optimiser of each of the three trained networks (RMSprop, the authors',
        on flat buffers: :class:`~hiem_sb3.common.optim.FlatRMSprop`)
    :param optimizer_kwargs: extra optimiser arguments (None with RMSprop: ``foreach=True``)
    """

    #: torch's RMSprop: one fused update per network, faster on CPU
    optimizer_defaults: ClassVar[dict[type[th.optim.Optimizer], dict[str, Any]]] = {th.optim.RMSprop: {"foreach": True}}
    acts_through: ClassVar[str] = "HIEM.predict, which carries the hierarchy state"

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        net_arch: int = 256,
        resolution: int = 10,
        history: int = HISTORY_LENGTH,
        subgoal_label_ids: Sequence[int] | None = None,
        optimizer_class: type[th.optim.Optimizer] = FlatRMSprop,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            observation_space, action_space, net_arch, resolution, history, optimizer_class, optimizer_kwargs
        )
        self.subgoal_label_ids = tuple(int(i) for i in (subgoal_label_ids or default_subgoal_label_ids(self.n_labels)))
        self.n_subgoals = len(self.subgoal_label_ids) + 1  # + "random"
        self.random_subgoal = self.n_subgoals - 1
        # label id of each sub-goal; the "random" sub-goal reads label 0 but gets a zero channel
        self.register_buffer("_subgoal_labels", th.tensor([*self.subgoal_label_ids, 0], dtype=th.long))
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        args = (self.resolution, self.history, self.net_arch)
        self.high = HighLevelNetwork(self.n_labels, self.n_subgoals, *args)
        self.low = LowLevelNetwork(self.n_actions, *args, n_labels=self.n_labels)
        self.proxy = LowLevelNetwork(self.n_actions, *args, n_labels=None)
        self.high_target = HighLevelNetwork(self.n_labels, self.n_subgoals, *args)
        self.low_target = LowLevelNetwork(self.n_actions, *args, n_labels=self.n_labels)
        self.proxy_target = LowLevelNetwork(self.n_actions, *args, n_labels=None)
        for online, target in self.network_pairs():
            self.start_target(online, target)
        self.optimizer_high = self.make_optimizer(self.high, lr_schedule)
        self.optimizer_low = self.make_optimizer(self.low, lr_schedule)
        self.optimizer_proxy = self.make_optimizer(self.proxy, lr_schedule)
        self.optimizer = self.optimizer_high  # SB3 expects one attribute of that name

    def network_pairs(self) -> list[tuple[nn.Module, nn.Module]]:
        """(online, target) pairs, in the order high, low (extrinsic), proxy."""
        return [
            (self.high, self.high_target),
            (self.low, self.low_target),
            (self.proxy, self.proxy_target),
        ]

    def optimizers(self) -> list[th.optim.Optimizer]:
        """The three optimisers, in the order of :meth:`network_pairs`."""
        return [self.optimizer_high, self.optimizer_low, self.optimizer_proxy]

    def subgoal_channel(self, seg: th.Tensor, subgoal: th.Tensor) -> th.Tensor:
        """The sub-goal's label channel of a ``(B, T, r, r, L)`` stack; zeros for "random".

        :return: ``(B, T, r, r)``
        """
        subgoal_labels: th.Tensor = self._subgoal_labels  # type: ignore[assignment]
        labels = subgoal_labels[subgoal.long()]
        index = labels.view(-1, 1, 1, 1, 1).expand(*seg.shape[:4], 1)
        channel = seg.gather(4, index).squeeze(4)
        is_object = (subgoal.long() != self.random_subgoal).to(seg.dtype).view(-1, 1, 1, 1)
        return channel * is_object

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(subgoal_label_ids=self.subgoal_label_ids)
        return data


CnnPolicy = HIEMPolicy
MlpPolicy = HIEMPolicy
