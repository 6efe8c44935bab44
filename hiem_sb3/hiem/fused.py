"""HIEM's gradient step written out by hand: one forward and one backward pass, no autograd.

:meth:`hiem_sb3.HIEM.compute_losses` states the losses with autograd; this module computes the
same losses and their gradients directly, for the networks of :class:`~hiem_sb3.hiem.policies.HIEMPolicy`
(chains of linear layers with ReLUs). Knowing the graph lets it skip what autograd cannot see is
unneeded, and batch what it would run apart:

- the online and target 1x1 convolutions over the label maps run as one product over the frames,
  which the buffer's s and s' share (:func:`~hiem_sb3.common.buffers.shared_history`);
- the online high level's s' rows carry no gradient under the authors' termination update (its
  Q(s', .) only picks the double-DQN argmax): their backward pass is left out, half of the high
  level's, where autograd back-propagates zeros through them;
- the Q and termination heads are one product; the target one-hots are row look-ups (the
  product of a one-hot with a matrix is its row, exactly); the ReLU masks of a layer's three
  input branches are taken at once;
- the gradients are written into the parameters' ``.grad`` tensors in place (the flat buffers of
  :class:`~hiem_sb3.common.optim.FlatRMSprop`), then clipped and stepped as the autograd path does.

The arithmetic is that of the autograd path up to the order of float additions: tests/test_same_math.py
checks the parameters after several updates against a plain re-statement of the losses.
:func:`supports` says which models it serves (the others take the autograd path).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch as th
from torch import nn

from hiem_sb3.common.buffers import shared_history
from hiem_sb3.common.networks import HighLevelNetwork, LowLevelNetwork
from hiem_sb3.hiem.losses import (
    batch_target,
    head_termination_gap,
    head_termination_value,
    intrinsic_target,
    termination_advantage,
    termination_weights,
)


def _onednn() -> Any:
    """oneDNN's fp32 linear (``x @ w.T + b``, optionally ReLU'd) where this torch has it and it agrees
    with ``addmm`` on a small product; else None. On the CPUs measured it runs HIEM's products at
    1.5-1.7x MKL's ``addmm`` on HIEM's shapes."""
    op = getattr(getattr(th.ops, "mkldnn", None), "_linear_pointwise", None)
    if op is None or not th.backends.mkldnn.is_available():
        return None
    try:
        generator = th.Generator().manual_seed(0)
        x, w, b = (th.rand(shape, generator=generator) for shape in ((5, 7), (3, 7), (3,)))
        if not th.allclose(op(x, w.t().t(), b, "relu", [], ""), th.addmm(b, x, w.t()).relu(), atol=1e-5):
            return None
    except RuntimeError:
        return None
    return op


_ONEDNN: list[Any] = []  # [op or None] once looked up


#: products of fewer multiply-adds than this go to ``addmm``: oneDNN's call costs about 12 us more
SMALL_PRODUCT = 700_000


def linear(x: th.Tensor, weight: th.Tensor, bias: th.Tensor | None = None, relu: bool = False) -> th.Tensor:
    """``x @ weight.T + bias``, ReLU'd if asked: oneDNN's on the CPU where available (for products
    of at least :data:`SMALL_PRODUCT` multiply-adds), else ``addmm``.

    The operands may be transposed or strided views (as the backward pass's are); a strided weight
    is copied first.

    :param x: ``(n, k)``
    :param weight: ``(m, k)``
    :param bias: ``(m,)`` or None
    :param relu: apply a ReLU
    """
    if not _ONEDNN:
        _ONEDNN.append(_onednn())
    op = _ONEDNN[0]
    big = x.shape[0] * x.shape[1] * weight.shape[0] >= SMALL_PRODUCT
    if op is not None and big and x.device.type == "cpu" and x.dtype == th.float32:
        if not (weight.is_contiguous() or weight.t().is_contiguous()):
            weight = weight.contiguous()  # oneDNN takes a padded weight by a slow path (1000x)
        return op(x, weight, bias, "relu" if relu else "none", [], "")
    out = x @ weight.t() if bias is None else th.addmm(bias, x, weight.t())
    return out.relu_() if relu else out


def _all_or_none_learn(module: nn.Module) -> bool:
    flags = {p.requires_grad for p in module.parameters()}
    return len(flags) <= 1


#: False: HIEM evaluates its networks as modules and updates them by autograd on
#: :meth:`~hiem_sb3.HIEM.compute_losses`, as before this module (for comparisons: the same math)
ENABLED = True


def standard_networks(policy: Any) -> bool:
    """Whether a HIEM policy's networks are :class:`HighLevelNetwork` and :class:`LowLevelNetwork`
    in float32, which this module's code evaluates (cheap enough to ask at every step), and
    :data:`ENABLED` is set.

    :param policy: a :class:`~hiem_sb3.hiem.policies.HIEMPolicy`
    """
    nets = (policy.high, policy.low, policy.proxy)
    return (
        ENABLED
        and type(nets[0]) is HighLevelNetwork
        and type(nets[1]) is LowLevelNetwork
        and type(nets[2]) is LowLevelNetwork
        and all(net.q_head.weight.dtype == th.float32 for net in nets)
    )


def supports(model: Any) -> bool:
    """Whether :func:`gradient_step` can update ``model`` (otherwise its autograd path does).

    It needs :func:`standard_networks`, each learning or frozen as a whole.

    :param model: a :class:`~hiem_sb3.HIEM`
    """
    policy = model.policy
    return standard_networks(policy) and all(_all_or_none_learn(n) for n in (policy.high, policy.low, policy.proxy))


def high_heads(high: Any, maps: th.Tensor, depth: th.Tensor, target: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """Q_h and the termination probabilities ``(n, G)`` of a :class:`HighLevelNetwork` from reduced maps.

    :param high: the network
    :param maps: ``(n, T r r)`` its reduced label maps (:meth:`HighLevelNetwork.reduce_maps`)
    :param depth: ``(n, T r r)``
    :param target: ``(n,)`` target ids
    """
    features = _trunk(high, maps, depth, target).features
    heads = linear(
        features, th.cat([high.q_head.weight, high.term_head.weight]), th.cat([high.q_head.bias, high.term_head.bias])
    )
    n_subgoals = high.q_head.weight.shape[0]
    return heads[:, :n_subgoals], th.sigmoid(heads[:, n_subgoals:])


def low_q(net: Any, channel: th.Tensor, depth: th.Tensor, target: th.Tensor | None) -> th.Tensor:
    """Q over atomic actions ``(n, A)`` of a :class:`LowLevelNetwork` (Q_l^e with ``target``, the proxy without).

    :param net: the network
    :param channel: ``(n, T r r)`` the sub-goal's label channel
    :param depth: ``(n, T r r)``
    :param target: ``(n,)`` target ids, or None for the proxy
    """
    return linear(_trunk(net, channel, depth, target).features, net.q_head.weight, net.q_head.bias)


class _Trunk(NamedTuple):
    """A forward pass's activations: the three branches' outputs side by side, and the fused features."""

    joint: th.Tensor  # (n, k H): ReLU outputs of the seg, depth (and target) layers
    features: th.Tensor  # (n, H)


def _learns(module: nn.Module) -> bool:
    return any(p.requires_grad for p in module.parameters())


def _trunk(net: Any, seg: th.Tensor, depth: th.Tensor, target: th.Tensor | None) -> _Trunk:
    """The fused features of a :class:`HighLevelNetwork` (``seg`` reduced maps) or :class:`LowLevelNetwork`.

    :param net: the network
    :param seg: ``(n, T r r)`` reduced maps or sub-goal channel
    :param depth: ``(n, T r r)``
    :param target: ``(n,)`` target ids (None: the proxy, which has none)
    """
    seg_fc, depth_fc = net.seg_fc[0], net.depth_fc[0]
    parts = [linear(seg, seg_fc.weight, seg_fc.bias, True), linear(depth, depth_fc.weight, depth_fc.bias, True)]
    if target is not None:
        target_fc = net.target_fc[0]
        parts.append((target_fc.weight.t()[target] + target_fc.bias).relu_())  # = one_hot(target) @ W^T, exactly
    joint = th.cat(parts, dim=1)
    fusion = net.fusion[0]
    return _Trunk(joint, linear(joint, fusion.weight, fusion.bias, True))


def _set_grad(param: th.Tensor, value: th.Tensor) -> None:
    if param.grad is None:
        param.grad = value.detach().clone()
    else:
        param.grad.copy_(value)


def _bias_grad(bias: th.Tensor, dz: th.Tensor) -> None:
    if bias.grad is None:
        bias.grad = dz.sum(0)
    else:
        th.sum(dz, 0, out=bias.grad)


def _relu_backward(grad: th.Tensor, output: th.Tensor) -> th.Tensor:
    """The gradient before a ReLU from the one after it and its output (autograd's own rule)."""
    return th.ops.aten.threshold_backward(grad, output, 0)


def _linear_grads(layer: Any, dz: th.Tensor, x: th.Tensor) -> None:
    """Weight and bias gradients of ``layer`` given the gradient ``dz`` at its output and its input ``x``."""
    _set_grad(layer.weight, linear(dz.t(), x.t()))
    _bias_grad(layer.bias, dz)


def _embedding_grads(layer: Any, dz: th.Tensor, target: th.Tensor) -> None:
    """Gradients of a linear layer fed one-hots of ``target``: rows of ``dz`` added up per target."""
    grad_t = dz.new_zeros(layer.weight.shape[1], layer.weight.shape[0]).index_add_(0, target, dz)
    _set_grad(layer.weight, grad_t.t())
    _bias_grad(layer.bias, dz)


def _trunk_backward(
    net: Any,
    trunk: _Trunk,
    d_features: th.Tensor,
    seg: th.Tensor,
    depth: th.Tensor,
    target: th.Tensor | None,
    need_seg_grad: bool,
) -> th.Tensor | None:
    """Write the trunk's parameter gradients from the gradient at its features; return the one at ``seg``.

    :param net: the network
    :param trunk: its forward pass on the rows that carry gradient
    :param d_features: ``(n, H)`` gradient at the fused features
    :param seg: ``(n, T r r)`` the seg input of those rows
    :param depth: ``(n, T r r)`` their depth input
    :param target: ``(n,)`` their targets (None: no target layer)
    :param need_seg_grad: also return the gradient at ``seg`` (the high level's reduced maps)
    """
    fusion = net.fusion[0]
    dz = _relu_backward(d_features, trunk.features)
    _linear_grads(fusion, dz, trunk.joint)
    d_joint = _relu_backward(linear(dz, fusion.weight.t()), trunk.joint)
    hidden = trunk.features.shape[1]
    d_seg = d_joint[:, :hidden]
    _linear_grads(net.seg_fc[0], d_seg, seg)
    _linear_grads(net.depth_fc[0], d_joint[:, hidden : 2 * hidden], depth)
    if target is not None:
        _embedding_grads(net.target_fc[0], d_joint[:, 2 * hidden :], target)
    return linear(d_seg, net.seg_fc[0].weight.t()) if need_seg_grad else None


def _zero_grads(module: nn.Module) -> None:
    for p in module.parameters():
        if p.grad is not None:
            p.grad.zero_()


class _Pair(NamedTuple):
    """The online high level's inputs: s's rows, then s''s."""

    seg: th.Tensor  # (2B, T r r) reduced maps
    depth: th.Tensor  # (2B, T r r)
    target: th.Tensor  # (2B,)


class _Inputs(NamedTuple):
    """A batch's inputs as ``(B, (T + 1) r r)`` frame rows: s is the first T frames of each, s' the last T."""

    seg: th.Tensor  # (B, T + 1, r, r, L) label maps
    depth: th.Tensor  # (B, (T + 1) r r)
    frame: int  # r r: the offset of s' in a row
    span: int  # T r r: the width of s and of s'


def _inputs(data: Any) -> _Inputs:
    both = shared_history(data.seg, data.next_seg)
    depth = shared_history(data.depth, data.next_depth)
    if both is None:  # not the buffer's views: stack them
        both = th.cat([data.seg, data.next_seg[:, -1:]], dim=1)
    if depth is None:
        depth = th.cat([data.depth, data.next_depth[:, -1:]], dim=1)
    batch, frames = both.shape[:2]
    span = data.depth[0].numel()
    return _Inputs(both, depth.reshape(batch, -1), span // (frames - 1), span)


def _rows(x: th.Tensor, inputs: _Inputs) -> tuple[th.Tensor, th.Tensor]:
    """s's and s''s histories of ``(B, (T + 1) r r)`` rows (views)."""
    return x[:, : inputs.span], x[:, inputs.frame : inputs.frame + inputs.span]


class Learning(NamedTuple):
    """Which networks of a policy learn (not frozen), asked once per update period."""

    high: bool
    low: bool
    proxy: bool


def learning_parts(policy: Any) -> Learning:
    """:class:`Learning` of a HIEM policy.

    :param policy: a :class:`~hiem_sb3.hiem.policies.HIEMPolicy`
    """
    return Learning(_learns(policy.high), _learns(policy.low), _learns(policy.proxy))


def gradient_step(
    model: Any, data: Any, learns: Learning | None = None
) -> tuple[dict[str, th.Tensor], list[nn.Module]]:
    """The gradients of one batch's losses, written into the networks' ``.grad``.

    Only the networks that learn from the batch get gradients, as the autograd path decides: the
    high level unless frozen, Q_l^e where ``trains_low`` and not frozen, the proxy where it is not
    frozen, trains, and the batch has object rows.

    :param model: a :class:`~hiem_sb3.HIEM` that :func:`supports` accepts
    :param data: a batch (:class:`~hiem_sb3.common.buffers.HIEMReplayBufferSamples`)
    :param learns: :func:`learning_parts` of its policy (None: asked here)
    :return: the losses (as :meth:`~hiem_sb3.HIEM.compute_losses` names them) and the networks
        that got gradients, in the order high, low, proxy
    """
    with th.no_grad():
        return _gradient_step(model, data, learns or learning_parts(model.policy))


def _gradient_step(m: Any, data: Any, learns: Learning) -> tuple[dict[str, th.Tensor], list[nn.Module]]:
    policy = m.policy
    high, high_t = policy.high, policy.high_target
    inputs = _inputs(data)
    batch, sg, target = data.subgoals.shape[0], data.subgoals, data.target
    rows = th.arange(batch, device=sg.device)
    seg_rows = inputs.seg.reshape(-1, inputs.seg.shape[-1])

    # the online and target 1x1 convolutions over every frame (s and s' share T - 1 of theirs)
    maps_online = th.mv(seg_rows, high.reduce.weight[0]).add_(high.reduce.bias).view(batch, -1)
    maps_target = th.mv(seg_rows, high_t.reduce.weight[0]).add_(high_t.reduce.bias).view(batch, -1)
    seg_s, seg_n = _rows(maps_online, inputs)
    depth_s, depth_n = _rows(inputs.depth, inputs)

    # the online high level on s and s', then its heads; the target one on s'
    pair = _Pair(th.cat([seg_s, seg_n]), th.cat([depth_s, depth_n]), th.cat([target, target]))
    trunk = _trunk(high, *pair)
    heads = _heads(high, trunk.features)
    n_subgoals = high.q_head.weight.shape[0]
    q, q_next, beta_logits = heads[:batch, :n_subgoals], heads[batch:, :n_subgoals], heads[:, n_subgoals:]
    heads_t = _heads(high_t, _trunk(high_t, _rows(maps_target, inputs)[1], depth_n, target).features)
    q_next_target = heads_t[:, :n_subgoals]

    if m.use_termination:
        beta_next = th.sigmoid(beta_logits[batch:])
        beta_u = th.sigmoid(heads_t[:, n_subgoals:]) if m.beta_next_from == "target" else beta_next
    else:  # no head: beta' fixed (0 by default, the paper's term = 0)
        beta_next, beta_u = th.zeros_like(q_next), th.full_like(q_next, m.fixed_termination)
    switch_cost = m.deliberation_cost if m.use_termination else 0.0
    forced = m.beta_forced == "ends"
    target_r = batch_target(data, q_next_target, q_next, beta_u, m.gamma, switch_cost, m.return_lower_bound, forced)
    residual = q[rows, sg] - target_r
    losses = {"high_loss": residual.square().mean()}

    # d/dheads: Q at s; the termination logits at s (the head alone) or at s' (through the trunk)
    d_heads = th.zeros_like(heads)
    d_heads[rows, sg] = residual * (2.0 / batch)
    margin = m.termination_margin + m.deliberation_cost
    trunk_rows = batch  # the rows of the online high level that carry gradient into its trunk
    if m.use_termination and m.termination_update == "head":
        b = th.sigmoid(beta_logits[rows, sg])
        weights = data.valid[rows, sg].float()
        gap = head_termination_gap(q, sg, data.valid, margin)
        losses["termination_loss"] = head_termination_value(b, gap, weights)
        d_heads[rows, n_subgoals + sg] = gap * (weights / weights.sum().clamp(min=1.0)) * (1.0 - b) * b
    elif m.use_termination:
        weights = termination_weights(data.dones, data.forced_ends, data.next_valid[rows, sg])
        epsilon = m.exploration_rate if m.termination_value == "behaviour" else 0.0
        advantage = termination_advantage(q_next, sg, data.next_valid, margin, epsilon)
        b = beta_next[rows, sg]
        share = weights / weights.sum().clamp(min=1.0)
        losses["termination_loss"] = (b * advantage * share).sum()
        d_heads[batch + rows, n_subgoals + sg] = advantage * share * (1.0 - b) * b
        trunk_rows = 2 * batch
    else:
        losses["termination_loss"] = th.zeros((), device=q.device)

    nets: list[nn.Module] = []
    if learns.high:
        nets.append(high)
        _high_backward(high, d_heads, trunk, pair, inputs, seg_rows, trunk_rows, m.use_termination)

    # the low levels read the sub-goal's label channel (the buffer's, or gathered from the maps)
    gathered = getattr(data, "channel", None)
    if gathered is None or gathered.dim() != 4 or gathered.shape[1] != inputs.seg.shape[1]:
        gathered = policy.subgoal_channel(inputs.seg, sg)
    channels = gathered.reshape(batch, -1)
    channel, next_channel = _rows(channels, inputs)
    is_object = (sg != m.random_subgoal).float()
    actions = data.actions
    if m.trains_low and learns.low:
        low = policy.low
        nets.append(low)
        trunk_l = _trunk(low, channel, depth_s, target)
        q_low = linear(trunk_l.features, low.q_head.weight, low.q_head.bias)
        residual = q_low[rows, actions] - target_r
        if m.low_random_rows:
            losses["low_loss"] = residual.square().mean()
            d_q = residual * (2.0 / batch)
        else:
            share = is_object / is_object.sum().clamp(min=1.0)
            losses["low_loss"] = (residual.square() * share).sum()
            d_q = residual * share * 2.0
        _q_backward(low, trunk_l, rows, actions, d_q, channel, depth_s, target)
    else:
        losses["low_loss"] = th.zeros((), device=q.device)

    proxy = policy.proxy
    if not learns.proxy:
        return losses, nets  # a frozen proxy: not computed (as compute_losses)
    if m.trains_proxy and is_object.sum() > 0:
        nets.append(proxy)
        trunk_p = _trunk(proxy, th.cat([channel, next_channel]), th.cat([depth_s, depth_n]), None)
        q_p = linear(trunk_p.features, proxy.q_head.weight, proxy.q_head.bias)
        best = q_p[batch:].argmax(dim=1)
        proxy_t = policy.proxy_target
        q_pt = linear(_trunk(proxy_t, next_channel, depth_n, None).features, proxy_t.q_head.weight, proxy_t.q_head.bias)
        target_i = intrinsic_target(data.intrinsic_rewards, data.proxy_dones, q_pt[rows, best], m.gamma)
        residual = q_p[rows, actions] - target_i
        share = is_object / is_object.sum()
        losses["proxy_loss"] = (residual.square() * share).sum()
        part = _Trunk(trunk_p.joint[:batch], trunk_p.features[:batch])
        _q_backward(proxy, part, rows, actions, residual * share * 2.0, channel, depth_s, None)
    else:
        losses["proxy_loss"] = th.zeros((), device=q.device)
    return losses, nets


def _heads(high: Any, features: th.Tensor) -> th.Tensor:
    """[Q | termination logits] ``(n, 2G)`` of a :class:`HighLevelNetwork` in one product."""
    weight = th.cat([high.q_head.weight, high.term_head.weight])
    return linear(features, weight, th.cat([high.q_head.bias, high.term_head.bias]))


def _q_backward(
    net: Any,
    trunk: _Trunk,
    rows: th.Tensor,
    actions: th.Tensor,
    d_q: th.Tensor,
    channel: th.Tensor,
    depth: th.Tensor,
    target: th.Tensor | None,
) -> None:
    """A :class:`LowLevelNetwork`'s gradients from the gradient ``d_q`` at its Q of each row's action."""
    d_q_all = trunk.features.new_zeros(len(rows), net.q_head.weight.shape[0])
    d_q_all[rows, actions] = d_q
    _linear_grads(net.q_head, d_q_all, trunk.features)
    _trunk_backward(net, trunk, linear(d_q_all, net.q_head.weight.t()), channel, depth, target, False)


def _high_backward(
    high: Any,
    d_heads: th.Tensor,
    trunk: _Trunk,
    pair: _Pair,
    inputs: _Inputs,
    seg_rows: th.Tensor,
    n: int,
    use_termination: bool,
) -> None:
    """The high level's gradients from the gradient at its heads ``(2B, 2G)`` (s rows, then s').

    :param high: the online high level
    :param d_heads: gradient at [Q | termination logits] of its forward pass on s and s'
    :param trunk: that forward pass
    :param pair: its inputs
    :param inputs: the batch's frames
    :param seg_rows: the label maps, one row of ``L`` per pixel of every frame
    :param n: rows of ``d_heads`` that are not zero (B: s only; 2B: s and s')
    :param use_termination: the termination head learns
    """
    batch, n_subgoals = d_heads.shape[0] // 2, high.q_head.weight.shape[0]
    d_heads, part = d_heads[:n], _Trunk(trunk.joint[:n], trunk.features[:n])
    _linear_grads(high.q_head, d_heads[:, :n_subgoals], part.features)
    if use_termination:
        _linear_grads(high.term_head, d_heads[:, n_subgoals:], part.features)
    else:
        _zero_grads(high.term_head)
    d_features = linear(d_heads[:, :n_subgoals], high.q_head.weight.t())
    if n > batch:  # "trunk": the termination loss reaches the trunk at s'
        d_features += linear(d_heads[:, n_subgoals:], high.term_head.weight.t())
    d_maps_rows = _trunk_backward(high, part, d_features, pair.seg[:n], pair.depth[:n], pair.target[:n], True)
    assert d_maps_rows is not None
    d_maps = d_maps_rows.new_zeros(batch, inputs.depth.shape[1])
    d_maps[:, : inputs.span] += d_maps_rows[:batch]
    if n > batch:
        d_maps[:, inputs.frame : inputs.frame + inputs.span] += d_maps_rows[batch:]
    _set_grad(high.reduce.weight, th.mv(seg_rows.t(), d_maps.view(-1)).view(1, -1))
    _set_grad(high.reduce.bias, d_maps.sum().view(1))


__all__ = [
    "Learning",
    "gradient_step",
    "high_heads",
    "learning_parts",
    "linear",
    "low_q",
    "standard_networks",
    "supports",
]
