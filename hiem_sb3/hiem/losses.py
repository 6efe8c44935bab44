"""HIEM's equations: the targets and losses of section III-D of the paper, as pure tensor functions.

Equations (3)-(4): the extrinsic target R shared by Q_h^e and Q_l^e (:func:`high_level_target`);
equation (5): the termination objective (:func:`termination_loss`, and the authors' form
:func:`head_termination_loss`); equation (6): the proxy's target on intrinsic reward
(:func:`intrinsic_target`). :meth:`hiem_sb3.HIEM.compute_losses` evaluates the networks and
calls these.
"""

from __future__ import annotations

from typing import Any

import torch as th

from hiem_sb3.hiem.policies import masked_argmax, masked_max


def chosen(values: th.Tensor, index: th.Tensor) -> th.Tensor:
    """Each row's value at its index: ``values[b, index[b]]``.

    :param values: ``(B, K)``
    :param index: ``(B,)`` long
    :return: ``(B,)``
    """
    return values.gather(1, index.unsqueeze(1)).squeeze(1)


def weighted_mse(prediction: th.Tensor, target: th.Tensor, weights: th.Tensor) -> th.Tensor:
    """Squared error averaged over the rows with weight 1 (0 where none has).

    :param prediction: ``(B,)``
    :param target: ``(B,)``
    :param weights: ``(B,)`` 1 for the rows that count, else 0
    """
    return ((prediction - target) ** 2 * weights).sum() / weights.sum().clamp(min=1.0)


def high_level_target(
    q_next_target: th.Tensor,
    q_next_online: th.Tensor,
    beta_next: th.Tensor,
    subgoals: th.Tensor,
    next_valid: th.Tensor,
    forced_ends: th.Tensor,
    rewards: th.Tensor,
    dones: th.Tensor,
    gamma: float,
    switch_cost: float = 0.0,
) -> tuple[th.Tensor, th.Tensor]:
    """R_1^e = r^e + gamma (1 - done) U(g, sg, s'), shared by Q_h^e and Q_l^e (equations 3-4).

    U = (1 - beta') Q'_h(s', sg) + beta' Q'_h(s', sg*), sg* = argmax over valid sub-goals of the
    online Q_h(s', .) (double DQN); beta' = term(s', sg), forced to 1 where the option ended
    anyway or sg is no longer valid in s'. ``switch_cost`` (a deliberation cost, Harb et al. 2017)
    is charged where the termination head chose to switch: U -= beta' * switch_cost there.

    :param q_next_target: target-network Q_h(s', .), ``(B, G)``
    :param q_next_online: online Q_h(s', .), ``(B, G)``
    :param beta_next: termination probability of each sub-goal in s', ``(B, G)``
    :param subgoals: running sub-goal, ``(B,)``
    :param next_valid: valid sub-goals in s', ``(B, G)`` bool
    :param forced_ends: 1 where the option ended at s' regardless of the termination head
    :param rewards: extrinsic rewards ``(B,)``
    :param dones: episode terminated ``(B,)``
    :param gamma: discount
    :param switch_cost: value lost by a switch the termination head decides (0: the paper's)
    :return: the target R ``(B,)`` and U ``(B,)``
    """
    sg = subgoals.long().unsqueeze(1)
    beta = beta_next.gather(1, sg).squeeze(1)
    still_valid = next_valid.gather(1, sg).squeeze(1)
    chosen = still_valid & (forced_ends < 0.5)
    beta = th.where(chosen, beta, th.ones_like(beta))
    best = masked_argmax(q_next_online, next_valid).unsqueeze(1)
    u = (1.0 - beta) * q_next_target.gather(1, sg).squeeze(1) + beta * q_next_target.gather(1, best).squeeze(1)
    u = u - switch_cost * beta * chosen.to(u.dtype)
    return rewards + gamma * (1.0 - dones) * u, u


def batch_target(
    data: Any,
    q_next_target: th.Tensor,
    q_next_online: th.Tensor,
    beta_next: th.Tensor,
    gamma: float,
    switch_cost: float,
    lower_bound: bool,
    forced: bool = True,
) -> th.Tensor:
    """:func:`high_level_target`'s R on a replay batch, bounded below by its observed returns if asked.

    :param data: the batch (:class:`~hiem_sb3.common.buffers.HIEMReplayBufferSamples`)
    :param q_next_target: target-network Q_h(s', .), ``(B, G)``
    :param q_next_online: online Q_h(s', .), ``(B, G)``
    :param beta_next: termination probability of each sub-goal in s', ``(B, G)``
    :param gamma: discount
    :param switch_cost: value lost by a switch the termination head decides
    :param lower_bound: R = max(R, the discounted return observed from s) (lower-bound Q-learning)
    :param forced: beta' is 1 where the option ended on its own (reached, lost, capped) as well as where
        its sub-goal is no longer valid; False: only the latter (the authors' HIEM code)
    """
    target_r, _ = high_level_target(
        q_next_target,
        q_next_online,
        beta_next,
        data.subgoals,
        data.next_valid,
        data.forced_ends if forced else th.zeros_like(data.forced_ends),
        data.extrinsic_rewards,
        data.dones,
        gamma,
        switch_cost,
    )
    return th.maximum(target_r, data.returns) if lower_bound else target_r


def head_termination_loss(
    beta: th.Tensor,
    q: th.Tensor,
    subgoals: th.Tensor,
    valid: th.Tensor,
    weights: th.Tensor,
    margin: float,
) -> th.Tensor:
    """The authors' termination loss, taken at s with the sub-goals valid at s.

    With f = Q_h(s, sg) - max over valid sg' of Q_h(s, sg') + xi (no gradient): beta * f where
    f >= 0 (continuing is worth it: push beta down), else (1 - beta) * (-f) (push beta up),
    averaged over the rows with weight 1.

    :param beta: termination probabilities at s with gradient, ``(B, G)``
    :param q: online Q_h(s, .), ``(B, G)`` (detached here)
    :param subgoals: running sub-goal, ``(B,)``
    :param valid: valid sub-goals in s, ``(B, G)``
    :param weights: 1 for the rows that count
    :param margin: xi
    """
    f = head_termination_gap(q.detach(), subgoals, valid, margin)
    return head_termination_value(chosen(beta, subgoals.long()), f, weights)


def head_termination_gap(q: th.Tensor, subgoals: th.Tensor, valid: th.Tensor, margin: float) -> th.Tensor:
    """f of :func:`head_termination_loss`: Q_h(s, sg) - max over valid sg' of Q_h(s, sg') + xi, ``(B,)``.

    :param q: online Q_h(s, .), ``(B, G)``
    :param subgoals: running sub-goal, ``(B,)``
    :param valid: valid sub-goals in s, ``(B, G)``
    :param margin: xi
    """
    return chosen(q, subgoals.long()) - masked_max(q, valid) + margin


def head_termination_value(beta: th.Tensor, gap: th.Tensor, weights: th.Tensor) -> th.Tensor:
    """:func:`head_termination_loss` from the running sub-goals' beta ``(B,)`` and f ``(B,)``; its
    gradient in beta is ``f * weights / max(sum(weights), 1)``.

    :param beta: termination probability of the running sub-goal at s
    :param gap: f
    :param weights: 1 for the rows that count
    """
    loss = th.where(gap >= 0, beta * gap, (1.0 - beta) * (-gap))
    return (loss * weights).sum() / weights.sum().clamp(min=1.0)


def termination_loss(
    beta_next: th.Tensor,
    q_next: th.Tensor,
    subgoals: th.Tensor,
    next_valid: th.Tensor,
    weights: th.Tensor,
    margin: float,
    epsilon: float = 0.0,
) -> th.Tensor:
    """Termination objective (equation 5): beta(s', sg) * (Q_h(s', sg) - V(s') + xi), averaged.

    V(s') = (1 - epsilon) max + epsilon mean over the valid sub-goals: the value of the
    epsilon-greedy high level (epsilon 0: the greedy one, the paper's). Gradients flow only through
    beta: where continuing is worth more than switching (advantage + xi > 0) beta is pushed down.

    :param beta_next: termination probabilities in s' with gradient, ``(B, G)``
    :param q_next: online Q_h(s', .), ``(B, G)`` (detached here)
    :param subgoals: running sub-goal, ``(B,)``
    :param next_valid: valid sub-goals in s', ``(B, G)``
    :param weights: 1 where the termination head decides (option not ended anyway, episode on)
    :param margin: xi, a small cost of switching (0.005 in the paper)
    :param epsilon: exploration rate of the high level whose value V is
    """
    advantage = termination_advantage(q_next.detach(), subgoals, next_valid, margin, epsilon)
    beta = chosen(beta_next, subgoals.long())
    return (beta * advantage * weights).sum() / weights.sum().clamp(min=1.0)


def termination_advantage(
    q_next: th.Tensor, subgoals: th.Tensor, next_valid: th.Tensor, margin: float, epsilon: float = 0.0
) -> th.Tensor:
    """Q_h(s', sg) - V(s') + xi of :func:`termination_loss`, ``(B,)``: its gradient in beta(s', sg)
    is this times ``weights / max(sum(weights), 1)``.

    :param q_next: online Q_h(s', .), ``(B, G)``
    :param subgoals: running sub-goal, ``(B,)``
    :param next_valid: valid sub-goals in s', ``(B, G)``
    :param margin: xi
    :param epsilon: exploration rate of the high level whose value V is
    """
    valid = next_valid.float()
    mean = (q_next * valid).sum(1) / valid.sum(1).clamp(min=1.0)
    value = (1.0 - epsilon) * masked_max(q_next, next_valid) + epsilon * mean
    return chosen(q_next, subgoals.long()) - value + margin


def termination_weights(dones: th.Tensor, forced_ends: th.Tensor, still_valid: th.Tensor) -> th.Tensor:
    """Rows where the termination head decides at s' (equation 5's): episode on, option not ended
    anyway, its sub-goal still valid.

    :param dones: episode terminated ``(B,)``
    :param forced_ends: 1 where the option ended at s' regardless of the termination head
    :param still_valid: the running sub-goal is valid in s' ``(B,)`` bool
    """
    return (1.0 - dones) * (1.0 - forced_ends) * still_valid.float()


def intrinsic_target(
    intrinsic_rewards: th.Tensor, proxy_dones: th.Tensor, q_next: th.Tensor, gamma: float
) -> th.Tensor:
    """The proxy's target (equation 6): r^i + gamma (1 - done^i) Q'_l^i(s', a*), double DQN.

    :param intrinsic_rewards: ``(B,)``
    :param proxy_dones: terminal for the proxy ``(B,)``
    :param q_next: target-network Q_l^i at s' of the online network's best action ``(B,)``
    :param gamma: discount
    """
    return intrinsic_rewards + gamma * (1.0 - proxy_dones) * q_next


__all__ = [
    "batch_target",
    "chosen",
    "head_termination_gap",
    "head_termination_loss",
    "head_termination_value",
    "high_level_target",
    "intrinsic_target",
    "termination_advantage",
    "termination_loss",
    "termination_weights",
    "weighted_mse",
]
