"""Network pieces and space checks shared by HIEM, OptionCritic and the baselines' trunk extractor.

:class:`HighLevelNetwork` is HIEM's high level (Q over sub-goals and termination, one trunk);
OptionCritic puts its option heads on the same trunk and :class:`~hiem_sb3.HIEMTrunkExtractor`
gives it to SB3's DQN and A2C. :class:`LowLevelNetwork` is HIEM's low level (extrinsic Q_l^e and
proxy Q_l^i). :func:`check_object_search_space` is the observation-space check of every algorithm here.
"""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from torch import nn

OBS_KEYS = ("segmentation", "depth", "target")


def masked_max(values: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """Max over the last dim where ``mask`` is True (rows need one True entry)."""
    return values.masked_fill(~mask, float("-inf")).max(dim=-1).values


def masked_argmax(values: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """Argmax over the last dim where ``mask`` is True (rows need one True entry)."""
    return values.masked_fill(~mask, float("-inf")).argmax(dim=-1)


class HighLevelNetwork(nn.Module):
    """Q_h^e(s, g, .) and term(s, g, .) over all sub-goals, sharing one trunk.

    The label channels of each frame are reduced to one by a 1x1 convolution; the segmentation,
    depth and target inputs each go through their own layer, are concatenated and fused.

    :param n_labels: number of segmentation labels (= size of the target one-hot)
    :param n_subgoals: number of sub-goals, "random" included
    :param resolution: side of the downsampled maps
    :param history: number of stacked frames
    :param hidden: units of every fully connected layer
    """

    def __init__(self, n_labels: int, n_subgoals: int, resolution: int, history: int, hidden: int) -> None:
        super().__init__()
        self.n_labels = n_labels
        flat = history * resolution * resolution
        # a 1x1 convolution with one filter over the label channels (maps are channels-last)
        self.reduce = nn.Linear(n_labels, 1)
        self.seg_fc = nn.Sequential(nn.Linear(flat, hidden), nn.ReLU())
        self.depth_fc = nn.Sequential(nn.Linear(flat, hidden), nn.ReLU())
        self.target_fc = nn.Sequential(nn.Linear(n_labels, hidden), nn.ReLU())
        self.fusion = nn.Sequential(nn.Linear(3 * hidden, hidden), nn.ReLU())
        self.q_head = nn.Linear(hidden, n_subgoals)
        self.term_head = nn.Linear(hidden, n_subgoals)

    def features(self, seg: th.Tensor, depth: th.Tensor, target: th.Tensor) -> th.Tensor:
        """The fused trunk embedding that the Q and termination heads read.

        :param seg: stacked per-label maps ``(B, T, r, r, L)`` in [0, 1] (channels last)
        :param depth: stacked depth maps ``(B, T, r, r)`` in [0, 1]
        :param target: target label ids ``(B,)``
        :return: ``(B, hidden)``
        """
        return self.fuse(self.reduce_maps(seg), depth, target)

    def reduce_maps(self, seg: th.Tensor) -> th.Tensor:
        """The 1x1 convolution over the label channels: ``(B, T, r, r, L)`` -> ``(B, T, r, r)``.

        It acts on each frame alone, so a batch of overlapping histories can share it (see
        :meth:`fuse`).

        :param seg: stacked per-label maps in [0, 1] (channels last)
        """
        reduced: th.Tensor = self.reduce(seg).squeeze(-1)
        return reduced

    def fuse(self, maps: th.Tensor, depth: th.Tensor, target: th.Tensor) -> th.Tensor:
        """:meth:`features` from the reduced maps of :meth:`reduce_maps`.

        :param maps: reduced segmentation maps ``(B, T, r, r)``
        :param depth: stacked depth maps ``(B, T, r, r)`` in [0, 1]
        :param target: target label ids ``(B,)``
        :return: ``(B, hidden)``
        """
        one_hot = nn.functional.one_hot(target.long(), self.n_labels).float()
        joint = th.cat(
            [
                self.seg_fc(maps.flatten(1)),
                self.depth_fc(depth.flatten(1)),
                self.target_fc(one_hot),
            ],
            dim=1,
        )
        fused: th.Tensor = self.fusion(joint)
        return fused

    def termination(self, features: th.Tensor) -> th.Tensor:
        """Termination probabilities ``(B, G)`` from :meth:`features`."""
        return th.sigmoid(self.term_head(features))

    def forward(self, seg: th.Tensor, depth: th.Tensor, target: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """:return: Q-values ``(B, G)`` and termination probabilities ``(B, G)``"""
        return self.heads(self.features(seg, depth, target))

    def heads(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Q-values and termination probabilities ``(B, G)`` from :meth:`features`."""
        return self.q_head(features), self.termination(features)


class LowLevelNetwork(nn.Module):
    """Q over atomic actions from the sub-goal's segmentation channel, depth and (optionally) the target.

    With ``n_labels`` set this is the extrinsic Q_l^e(s, g, sg, .); with ``n_labels=None`` the
    proxy Q_l^i(s, sg, .).

    :param n_actions: number of atomic actions
    :param resolution: side of the downsampled maps
    :param history: number of stacked frames
    :param hidden: units of every fully connected layer
    :param n_labels: size of the target one-hot, ``None`` for no target input
    """

    def __init__(
        self,
        n_actions: int,
        resolution: int,
        history: int,
        hidden: int,
        n_labels: int | None,
    ) -> None:
        super().__init__()
        self.n_labels = n_labels
        flat = history * resolution * resolution
        self.seg_fc = nn.Sequential(nn.Linear(flat, hidden), nn.ReLU())
        self.depth_fc = nn.Sequential(nn.Linear(flat, hidden), nn.ReLU())
        n_inputs = 2
        if n_labels is not None:
            self.target_fc = nn.Sequential(nn.Linear(n_labels, hidden), nn.ReLU())
            n_inputs = 3
        self.fusion = nn.Sequential(nn.Linear(n_inputs * hidden, hidden), nn.ReLU())
        self.q_head = nn.Linear(hidden, n_actions)

    def forward(self, subgoal_seg: th.Tensor, depth: th.Tensor, target: th.Tensor | None = None) -> th.Tensor:
        """:return: Q-values ``(B, n_actions)``"""
        parts = [self.seg_fc(subgoal_seg.flatten(1)), self.depth_fc(depth.flatten(1))]
        if self.n_labels is not None:
            assert target is not None, "the extrinsic low-level network needs the target"
            parts.append(self.target_fc(nn.functional.one_hot(target.long(), self.n_labels).float()))
        return self.q_head(self.fusion(th.cat(parts, dim=1)))


def check_object_search_space(observation_space: spaces.Space) -> None:
    """Raise ``ValueError`` unless the space is an ObjectSearch-style Dict space."""
    spaces_ = getattr(observation_space, "spaces", None)
    if not isinstance(observation_space, spaces.Dict) or spaces_ is None:
        problem = f"got {type(observation_space).__name__}"
    elif missing := [key for key in OBS_KEYS if key not in spaces_]:
        problem = f"missing {missing} (got {list(spaces_)})"
    else:
        seg, depth, target = (spaces_[key] for key in OBS_KEYS)
        problem = ""
        if not isinstance(target, spaces.Discrete):
            problem = f"'target' must be Discrete(n_labels), got {target}"
        elif not isinstance(seg, spaces.Box) or len(seg.shape) != 2:
            problem = f"'segmentation' must be a Box of shape (H, W), got {seg}"
        elif not isinstance(depth, spaces.Box) or depth.shape != seg.shape:
            problem = f"'depth' must be a Box of shape {seg.shape}, got {depth}"
    if problem:
        raise ValueError(f"HIEM needs the ObjectSearch-v0 Dict observation space with keys {list(OBS_KEYS)}: {problem}")


__all__ = [
    "OBS_KEYS",
    "HighLevelNetwork",
    "LowLevelNetwork",
    "check_object_search_space",
    "masked_argmax",
    "masked_max",
]
