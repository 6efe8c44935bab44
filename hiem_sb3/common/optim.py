"""RMSprop on one flat buffer per parameter group, and a gradient clip that reads it.

HIEM's networks are small (about 160k parameters each, in a dozen tensors). On the CPU, an update
of such a network costs more in per-tensor overhead than in arithmetic: ``torch.optim.RMSprop``
with ``foreach=True`` falls back to a loop over the tensors on the CPU, as does
``torch.nn.utils.clip_grad_norm_``. :class:`FlatRMSprop` keeps each group's parameters, gradients
and running averages as views of one contiguous buffer each, so that its step is a handful of
element-wise passes over one tensor, and :func:`clip_grad_norm_` clips such gradients with one
norm and one product. Together they take about a third of the time of their torch counterparts
(``benchmarks/train_throughput.py``'s ``--part update``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any, NamedTuple

import numpy as np
import torch as th


class _FlatGroup(NamedTuple):
    param: th.Tensor
    grad: th.Tensor
    square_avg: th.Tensor
    step: th.Tensor


class FlatRMSprop(th.optim.RMSprop):
    """:class:`torch.optim.RMSprop` whose step runs on one flat buffer per parameter group.

    The arithmetic is RMSprop's own (the same element-wise operations in the same order; on the CPU
    the square root is NumPy's, correctly rounded, where torch's may differ by one unit in the last
    place, and which is 5-30x faster on the zeros and subnormal numbers of running averages that
    only decay), and so is the ``state_dict``: a model saved with either loads into the other.
    Groups with momentum, ``centered``, ``maximize``, ``capturable`` or ``differentiable``, or
    with parameters of several devices or dtypes, are stepped by RMSprop's own code.

    At its first step (and again whenever something replaced a parameter's tensor, a gradient or a
    running average: ``load_state_dict``, ``module.to(device)``) the group's tensors are copied into
    flat buffers and become views of them. Gradients therefore stay allocated: :meth:`zero_grad`
    zeroes them in place (``set_to_none`` is ignored for flat groups), and a parameter that got no
    gradient in a backward pass is stepped with a zero gradient (its running average decays and
    the parameter does not move) where ``RMSprop`` would skip it.

    :param params: parameters or parameter groups
    :param lr: learning rate
    :param alpha: smoothing constant of the running average of squared gradients
    :param eps: term added to the denominator
    :param weight_decay: L2 penalty
    :param momentum: momentum factor (a group with momentum takes RMSprop's own step)
    :param centered: centred RMSprop (RMSprop's own step)
    :param kwargs: the other arguments of :class:`torch.optim.RMSprop` (``foreach``, ``maximize``...)
    """

    def __init__(
        self,
        params: Iterable[Any],
        lr: float = 1e-2,
        alpha: float = 0.99,
        eps: float = 1e-8,
        weight_decay: float = 0.0,
        momentum: float = 0.0,
        centered: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            params,
            lr=lr,
            alpha=alpha,
            eps=eps,
            weight_decay=weight_decay,
            momentum=momentum,
            centered=centered,
            **kwargs,
        )
        self._flat: dict[int, _FlatGroup] = {}
        self._scratch: dict[int, th.Tensor] = {}  # per flat group: room for the denominators

    @staticmethod
    def _flattenable(group: dict[str, Any]) -> bool:
        params = group["params"]
        return (
            len(params) > 0
            and group["momentum"] == 0
            and not group["centered"]
            and not group.get("maximize", False)
            and not group.get("capturable", False)
            and not group.get("differentiable", False)
            and not isinstance(group["lr"], th.Tensor)
            and all(p.device == params[0].device and p.dtype == params[0].dtype for p in params)
            and all(not p.is_sparse and not th.is_complex(p) for p in params)
        )

    def _is_laid_out(self, flat: _FlatGroup, group: dict[str, Any]) -> bool:
        """Whether every tensor of the group is still the view of its flat buffer that it was made."""
        offset = 0
        base = (flat.param.data_ptr(), flat.grad.data_ptr(), flat.square_avg.data_ptr())
        size = flat.param.element_size()
        for p in group["params"]:
            state = self.state.get(p, {})
            avg, grad = state.get("square_avg"), p.grad
            if (
                avg is None
                or grad is None
                or p.data_ptr() != base[0] + offset * size
                or grad.data_ptr() != base[1] + offset * size
                or avg.data_ptr() != base[2] + offset * size
            ):
                return False
            offset += p.numel()
        return True

    @th.no_grad()
    def _lay_out(self, group: dict[str, Any]) -> _FlatGroup:
        """Copy the group's parameters, gradients and state into flat buffers and make them views."""
        params: list[th.Tensor] = group["params"]
        total = sum(p.numel() for p in params)
        like = params[0]
        flat = _FlatGroup(
            param=like.new_empty(total),
            grad=like.new_zeros(total),
            square_avg=like.new_zeros(total),
            step=th.zeros(len(params), dtype=th.float32),
        )
        offset = 0
        for i, p in enumerate(params):
            n, shape, state = p.numel(), p.shape, self.state[p]
            flat.param[offset : offset + n].copy_(p.reshape(-1))
            p.data = flat.param[offset : offset + n].view(shape)
            if p.grad is not None:
                flat.grad[offset : offset + n].copy_(p.grad.reshape(-1))
            p.grad = flat.grad[offset : offset + n].view(shape)
            if "square_avg" in state:
                flat.square_avg[offset : offset + n].copy_(state["square_avg"].reshape(-1))
                flat.step[i] = float(state["step"])
            state["square_avg"] = flat.square_avg[offset : offset + n].view(shape)
            state["step"] = flat.step[i]
            offset += n
        return flat

    def _sqrt(self, index: int, square_avg: th.Tensor) -> th.Tensor:
        """``square_avg.sqrt()`` into a buffer kept for the group; on the CPU by NumPy.

        torch's vectorised CPU square root is 5x slower on zeros and 30x on subnormal numbers than
        on others (a running average that only decays becomes subnormal in about 7,000 steps, and
        the parameters that never get a gradient keep zeros), and may round off by one unit in the
        last place; NumPy's is the processor's, correctly rounded, at one speed.
        """
        out = self._scratch.get(index)
        if out is None or out.shape != square_avg.shape or out.device != square_avg.device:
            out = self._scratch[index] = th.empty_like(square_avg)
        if square_avg.device.type == "cpu":
            np.sqrt(square_avg.numpy(), out=out.numpy())
            return out
        return th.sqrt(square_avg, out=out)

    def _flat_group(self, index: int, group: dict[str, Any]) -> _FlatGroup | None:
        """The group's flat buffers (laid out afresh where needed), None for a group RMSprop steps itself."""
        if not self._flattenable(group):
            self._flat.pop(index, None)
            return None
        flat = self._flat.get(index)
        if flat is None or not self._is_laid_out(flat, group):
            flat = self._flat[index] = self._lay_out(group)
        return flat

    @contextmanager
    def _only(self, groups: list[dict[str, Any]]) -> Iterator[None]:
        """RMSprop's own methods see only ``groups`` (those not laid out flat) meanwhile."""
        kept, self.param_groups = self.param_groups, groups
        try:
            yield
        finally:
            self.param_groups = kept

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Zero the gradients: in place for the flat groups, as torch does for the others.

        :param set_to_none: for the groups not laid out flat: set gradients to None instead of zeroing
        """
        others = []
        for index, group in enumerate(self.param_groups):
            flat = self._flat.get(index)
            if flat is not None and self._is_laid_out(flat, group):
                flat.grad.zero_()
            else:
                others.append(group)
        if others:
            with self._only(others):
                super().zero_grad(set_to_none=set_to_none)

    @th.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        """One RMSprop step.

        :param closure: re-evaluates the model and returns the loss (optional)
        """
        loss = None
        if closure is not None:
            with th.enable_grad():
                loss = closure()
        others = []
        for index, group in enumerate(self.param_groups):
            if all(p.grad is None for p in group["params"]) and index not in self._flat:
                continue  # RMSprop's rule: no gradient, no step
            flat = self._flat_group(index, group)
            if flat is None:
                others.append(group)
                continue
            self._step_flat(index, group, flat)
        if others:
            with self._only(others):
                super().step()
        return loss

    def _step_flat(self, index: int, group: dict[str, Any], flat: _FlatGroup) -> None:
        """RMSprop's arithmetic on a group's flat buffers."""
        grad = flat.grad
        if group["weight_decay"] != 0:
            grad = grad.add(flat.param, alpha=group["weight_decay"])
        flat.step.add_(1.0)
        flat.square_avg.mul_(group["alpha"]).addcmul_(grad, grad, value=1 - group["alpha"])
        avg = self._sqrt(index, flat.square_avg).add_(group["eps"])
        flat.param.addcdiv_(grad, avg, value=-group["lr"])

    @th.no_grad()
    def clip_and_step(self, max_norm: float, split: int | None = None) -> bool:
        """:func:`clip_grad_norm_` then :meth:`step`, for an optimiser of one group laid out flat, in
        a few operations on its buffers (the per-parameter bookkeeping of both is for the general case).

        :param max_norm: largest norm kept
        :param split: clip the gradient's first ``split`` elements (the first parameters' in the group's
            order) and the rest each on their own (None: the whole)
        :return: whether it did so; False (nothing done) where the optimiser is not one group laid
            out flat yet (its first :meth:`step` lays it out)
        """
        if len(self.param_groups) != 1:
            return False
        group, flat = self.param_groups[0], self._flat.get(0)
        if flat is None or not self._flattenable(group) or not self._is_laid_out(flat, group):
            return False
        parts = (flat.grad,) if split is None else (flat.grad[:split], flat.grad[split:])
        for part in parts:
            if part.numel():
                _clip_flat(part, max_norm)
        self._step_flat(0, group, flat)
        return True


def _contiguous_view(tensors: list[th.Tensor]) -> th.Tensor | None:
    """One flat tensor over ``tensors`` where they lie back to back in one storage, else None."""
    first = tensors[0]
    storage, start, expected = first.untyped_storage(), first.storage_offset(), first.storage_offset()
    for t in tensors:
        if (
            not t.is_contiguous()
            or t.dtype != first.dtype
            or t.untyped_storage().data_ptr() != storage.data_ptr()
            or t.storage_offset() != expected
        ):
            return None
        expected += t.numel()
    return first.new_empty(0).set_(storage, start, (expected - start,), (1,))


def clip_grad_norm_(parameters: Iterable[th.Tensor], max_norm: float) -> th.Tensor:
    """Clip the gradients' global 2-norm at ``max_norm``, as :func:`torch.nn.utils.clip_grad_norm_`.

    Where the gradients are back-to-back views of one buffer (as :class:`FlatRMSprop` makes them),
    the norm and the scaling each run once over that buffer; otherwise this is torch's function.
    The norm agrees with torch's to float rounding (it is summed in another order).

    :param parameters: parameters whose gradients are clipped (those without a gradient are left out)
    :param max_norm: largest norm kept
    :return: the total norm before clipping
    """
    params = list(parameters)
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return th.zeros(())
    flat = _contiguous_view(grads)
    if flat is None:
        return th.nn.utils.clip_grad_norm_(params, max_norm)
    return _clip_flat(flat, max_norm)


def _clip_flat(flat: th.Tensor, max_norm: float) -> th.Tensor:
    """Clip one flat gradient's 2-norm at ``max_norm`` in place, as torch's clip; the norm before."""
    total = th.linalg.vector_norm(flat)
    coefficient = max_norm / (total + 1e-6)
    if flat.device.type != "cpu":
        flat.mul_(th.clamp(coefficient, max=1.0))
    elif coefficient < 1.0:  # torch multiplies by the coefficient clamped at 1, which changes nothing at 1
        flat.mul_(coefficient)
    return total


__all__ = ["FlatRMSprop", "clip_grad_norm_"]
