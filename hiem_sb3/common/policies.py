"""What the policies of HIEM, HindsightDQN and OptionCritic share: SB3's ``BasePolicy`` on ObjectSearch-v0's inputs."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from hiem_sb3.common.networks import check_object_search_space


class ObjectSearchPolicy(BasePolicy):
    """Base of :class:`~hiem_sb3.HIEMPolicy`, :class:`~hiem_sb3.dqn.HindsightDQNPolicy` and
    :class:`~hiem_sb3.option_critic.OptionCriticPolicy`.

    Each reads the downsampled, stacked maps its algorithm builds, not raw observations: acting
    needs the algorithm's ``predict`` state, so ``forward`` and ``_predict`` refuse. A subclass
    builds its networks after this constructor, each with :meth:`make_optimizer`, and each target
    copy with :meth:`start_target`.

    :param observation_space: the ``ObjectSearch-v0`` Dict observation space
    :param action_space: Discrete atomic actions
    :param net_arch: units of each fully connected layer
    :param resolution: side of the downsampled segmentation/depth maps
    :param history: number of stacked frames
    :param optimizer_class: optimiser class
    :param optimizer_kwargs: extra optimiser arguments (None: :attr:`optimizer_defaults` for the class)
    """

    #: optimiser class -> the arguments it gets when ``optimizer_kwargs`` is None
    optimizer_defaults: ClassVar[dict[type[th.optim.Optimizer], dict[str, Any]]] = {}
    #: what acts instead of ``forward``, for its error message
    acts_through: ClassVar[str] = "its algorithm's predict"

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Discrete,
        net_arch: int,
        resolution: int,
        history: int,
        optimizer_class: type[th.optim.Optimizer],
        optimizer_kwargs: dict[str, Any] | None,
    ) -> None:
        if optimizer_kwargs is None and optimizer_class in self.optimizer_defaults:
            optimizer_kwargs = dict(self.optimizer_defaults[optimizer_class])
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=False,
        )
        check_object_search_space(observation_space)
        target_space = observation_space["target"]
        assert isinstance(target_space, spaces.Discrete)
        self.n_labels = int(target_space.n)
        self.n_actions = int(action_space.n)
        self.net_arch = net_arch
        self.resolution = resolution
        self.history = history

    def make_optimizer(self, network: nn.Module, lr_schedule: Schedule) -> th.optim.Optimizer:
        """An optimiser of ``optimizer_class`` over ``network``'s parameters, at the schedule's first rate.

        :param network: the network it trains
        :param lr_schedule: learning rate schedule
        """
        optimizer_class: Any = self.optimizer_class
        return optimizer_class(network.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    @staticmethod
    def start_target(online: nn.Module, target: nn.Module) -> None:
        """Make ``target`` a copy of ``online`` that no gradient reaches (target networks are copied, not trained).

        :param online: the trained network
        :param target: its target copy
        """
        target.load_state_dict(online.state_dict())
        target.requires_grad_(False)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        # what BasePolicy.load passes back to the constructor: these policies never normalise images
        # (the argument is fixed above), and a loaded policy alone needs no learning rate (as SB3's own)
        del data["normalize_images"]
        data.update(
            lr_schedule=self._dummy_schedule,
            net_arch=self.net_arch,
            resolution=self.resolution,
            history=self.history,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )
        return data

    def forward(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        raise NotImplementedError(f"{type(self).__name__} acts through {self.acts_through}")

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        raise NotImplementedError(f"{type(self).__name__} acts through {self.acts_through}")


__all__ = ["ObjectSearchPolicy"]
