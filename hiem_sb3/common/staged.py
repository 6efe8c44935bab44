"""Staged training: start a model from parts of a saved one, and keep chosen parts frozen.

The authors never trained HIEM from scratch: the proxy was trained first, then h-DQN from it, then
HIEM from the h-DQN's high level and proxy with the proxy frozen. A *part* names a module of the
policy by its dotted path: ``"high"``, ``"low"``, ``"proxy"`` (HIEM's three networks), or a piece of
one, e.g. ``"high.term_head"``. Copying a part also copies its target network's twin
(``high_target`` for ``high``), so that the first targets are the loaded values.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from typing import Any

import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm


def _module(policy: th.nn.Module, path: str) -> th.nn.Module:
    module: Any = policy
    for name in path.split("."):
        children = dict(module.named_children())
        if name not in children:
            valid = ", ".join(sorted(children))
            raise ValueError(f"unknown part {path!r} of {type(policy).__name__}: {name!r} is not one of {valid}")
        module = children[name]
    return module


def _target_path(path: str) -> str:
    head, _, rest = path.partition(".")
    return f"{head}_target" + (f".{rest}" if rest else "")


def check_parts(policy: th.nn.Module, parts: Iterable[str]) -> tuple[str, ...]:
    """The parts as a tuple, each checked to name a module of ``policy``.

    :param policy: the policy
    :param parts: dotted module paths
    """
    if isinstance(parts, str):  # one name, not its letters
        parts = (parts,)
    out = tuple(parts)
    for path in out:
        _module(policy, path)
    return out


def load_source(source: str | os.PathLike[str] | BaseAlgorithm, algo: type[BaseAlgorithm]) -> BaseAlgorithm:
    """A model to copy parts from: ``source`` itself, or loaded from a saved ``.zip``.

    :param source: a model, or the path of one saved by ``algo`` (or a subclass sharing its policy)
    :param algo: the class that loads a path
    """
    if isinstance(source, BaseAlgorithm):
        return source
    if not os.path.exists(source) and not os.path.exists(f"{source}.zip"):
        raise FileNotFoundError(f"init_from: no saved model at {os.fspath(source)!r}")
    return algo.load(os.fspath(source), device="cpu")


def copy_parts(dest: th.nn.Module, src: th.nn.Module, parts: Sequence[str]) -> None:
    """Copy the weights of each part (and of its target twin, where the destination has one).

    :param dest: the policy written to
    :param src: the policy read from
    :param parts: dotted module paths, as from :func:`check_parts`
    """
    for path in parts:
        state = _module(src, path).state_dict()
        try:
            _module(dest, path).load_state_dict(state)
        except RuntimeError as err:  # shapes differ: other net_arch, labels or history
            raise ValueError(f"init_from: part {path!r} does not fit this model: {err}") from err
        twin = _target_path(path)
        try:
            target = _module(dest, twin)
        except ValueError:
            continue
        target.load_state_dict(state)


def _optimizers(model: BaseAlgorithm) -> list[th.optim.Optimizer]:
    policy: Any = model.policy
    return list(policy.optimizers()) if hasattr(policy, "optimizers") else [policy.optimizer]


def copy_optimizer_state(dest: BaseAlgorithm, src: BaseAlgorithm, parts: Sequence[str]) -> int:
    """Copy the optimiser state of each part's parameters (RMSprop's running average of squared
    gradients and its step count) from ``src``'s optimisers to ``dest``'s, as a restore of the
    authors' TensorFlow checkpoints did with the weights; the other parameters keep theirs.

    :param dest: the model written to
    :param src: the model read from (the same policy class and sizes)
    :param parts: dotted module paths, as from :func:`check_parts`
    :return: the parameters whose state was copied (those with none in ``src`` are left alone)
    """
    held = {id(p): state for optimizer in _optimizers(src) for p, state in optimizer.state.items()}
    owner = {id(p): o for o in _optimizers(dest) for group in o.param_groups for p in group["params"]}
    copied = 0
    for path in parts:
        pairs = zip(_module(dest.policy, path).parameters(), _module(src.policy, path).parameters(), strict=True)
        for to, of in pairs:
            state, optimizer = held.get(id(of)), owner.get(id(to))
            if state and optimizer is not None:
                optimizer.state[to] = {k: v.detach().clone() if th.is_tensor(v) else v for k, v in state.items()}
                copied += 1
    return copied


def set_frozen(policy: th.nn.Module, parts: Sequence[str]) -> None:
    """Stop gradients into each part (and its target twin): losses on them are then skipped.

    :param policy: the policy
    :param parts: dotted module paths
    """
    for path in parts:
        for param in _module(policy, path).parameters():
            param.requires_grad_(False)
