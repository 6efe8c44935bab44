"""FlatRMSprop and the flat gradient clip: RMSprop's numbers, RMSprop's state, torch's clip."""

from __future__ import annotations

import copy
from typing import Any

import pytest
import torch as th

from hiem_sb3.common.networks import HighLevelNetwork
from hiem_sb3.common.optim import FlatRMSprop, clip_grad_norm_


def batch(seed: int = 0) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    g = th.Generator().manual_seed(seed)
    return (
        th.rand(16, 4, 10, 10, 41, generator=g),
        th.rand(16, 4, 10, 10, generator=g),
        th.randint(0, 41, (16,), generator=g),
    )


def loss(net: HighLevelNetwork, seed: int) -> th.Tensor:
    q, beta = net(*batch(seed))
    return q.square().mean() + beta.mean()


def train(net: HighLevelNetwork, optimizer: th.optim.Optimizer, steps: int, clip: Any = None, start: int = 0) -> None:
    for k in range(start, start + steps):
        optimizer.zero_grad()
        loss(net, k).backward()
        if clip is not None:
            clip(net.parameters(), 0.05)
        optimizer.step()


def pair(**kwargs: Any) -> tuple[HighLevelNetwork, th.optim.Optimizer, HighLevelNetwork, th.optim.Optimizer]:
    th.manual_seed(0)
    net = HighLevelNetwork(41, 37, 10, 4, 32)
    twin = copy.deepcopy(net)
    return (
        net,
        th.optim.RMSprop(net.parameters(), lr=1e-3, foreach=True, **kwargs),
        twin,
        FlatRMSprop(twin.parameters(), lr=1e-3, **kwargs),
    )


def assert_same(a: th.nn.Module, b: th.nn.Module) -> None:
    """The same parameters to the rounding of RMSprop's square root (NumPy's correctly rounded one in
    FlatRMSprop, torch's, which may be one unit in the last place off, in RMSprop), which RMSprop's
    scaling of small gradients carries up to 1e-6 in 15 steps of 1e-3; a missed step or a lost
    running average is a 1e-3 difference."""
    for (name, p), q in zip(a.named_parameters(), b.parameters(), strict=True):
        th.testing.assert_close(p, q, rtol=1e-5, atol=1e-5, msg=name)


@pytest.mark.parametrize("kwargs", [{}, {"weight_decay": 1e-2, "alpha": 0.9, "eps": 1e-5}])
def test_flat_rmsprop_gives_rmsprops_parameters(kwargs: dict[str, Any]) -> None:
    net, optimizer, twin, flat = pair(**kwargs)
    train(net, optimizer, 15)
    train(twin, flat, 15)
    assert_same(net, twin)
    assert flat._flat, "the group was not laid out flat"
    # the parameters are views of one buffer, and the module still sees every update through them
    buffer = flat._flat[0].param
    assert all(p.untyped_storage().data_ptr() == buffer.untyped_storage().data_ptr() for p in twin.parameters())


def test_a_group_with_momentum_takes_rmsprops_own_step() -> None:
    net, optimizer, twin, flat = pair(momentum=0.9, centered=True)
    train(net, optimizer, 5)
    train(twin, flat, 5)
    assert_same(net, twin)
    assert not flat._flat


def test_state_dicts_load_both_ways_and_the_runs_go_on_alike() -> None:
    net, optimizer, twin, flat = pair()
    train(net, optimizer, 5)
    train(twin, flat, 5)
    state = flat.state_dict()
    assert set(state["state"][0]) == {"step", "square_avg"} and float(state["state"][0]["step"]) == 5
    # RMSprop's state into FlatRMSprop (as an old checkpoint is loaded): laid out afresh, same numbers
    fresh_net = copy.deepcopy(net)
    fresh = FlatRMSprop(fresh_net.parameters(), lr=1e-3)
    fresh.load_state_dict(copy.deepcopy(optimizer.state_dict()))  # (load_state_dict keeps the tensors it gets)
    # FlatRMSprop's state into RMSprop
    back_net = copy.deepcopy(twin)
    back = th.optim.RMSprop(back_net.parameters(), lr=1e-3, foreach=True)
    back.load_state_dict(copy.deepcopy(state))
    for n, o in ((net, optimizer), (twin, flat), (fresh_net, fresh), (back_net, back)):
        train(n, o, 5, start=5)
    for other in (twin, fresh_net, back_net):
        assert_same(net, other)


def test_loading_module_weights_keeps_the_flat_layout_in_step() -> None:
    net, optimizer, twin, flat = pair()
    train(net, optimizer, 3)
    train(twin, flat, 3)
    source = HighLevelNetwork(41, 37, 10, 4, 32)
    net.load_state_dict(source.state_dict())
    twin.load_state_dict(source.state_dict())  # in place: the views stay views
    train(net, optimizer, 3, start=3)
    train(twin, flat, 3, start=3)
    assert_same(net, twin)
    # a parameter whose tensor was replaced is laid out again at the next step
    with th.no_grad():
        twin.q_head.weight.data = twin.q_head.weight.data.clone()
        net.q_head.weight.data = net.q_head.weight.data.clone()
    train(net, optimizer, 2, start=6)
    train(twin, flat, 2, start=6)
    assert_same(net, twin)


def test_zero_grad_zeroes_flat_gradients_in_place() -> None:
    _, _, twin, flat = pair()
    train(twin, flat, 1)
    loss(twin, 1).backward()
    grads = [p.grad for p in twin.parameters()]
    flat.zero_grad()
    assert all(p.grad is g and not g.any() for p, g in zip(twin.parameters(), grads, strict=True))


def test_flat_clip_agrees_with_torch_and_falls_back_on_scattered_gradients() -> None:
    net, optimizer, twin, flat = pair()
    train(net, optimizer, 4, clip=th.nn.utils.clip_grad_norm_)
    train(twin, flat, 4, clip=clip_grad_norm_)
    for p, q in zip(net.parameters(), twin.parameters(), strict=True):
        th.testing.assert_close(p, q, rtol=0, atol=1e-5)
    # flat gradients: one norm over the buffer, the same as torch's
    flat.zero_grad()
    loss(twin, 9).backward()
    reference = [p.grad.clone() for p in twin.parameters()]
    norm = clip_grad_norm_(twin.parameters(), 0.01)
    expected = th.linalg.vector_norm(th.cat([g.flatten() for g in reference]))
    th.testing.assert_close(norm, expected, rtol=1e-5, atol=0)
    for p, g in zip(twin.parameters(), reference, strict=True):
        th.testing.assert_close(p.grad, g * (0.01 / (expected + 1e-6)), rtol=1e-4, atol=1e-9)
    # gradients that are separate tensors (torch's RMSprop): torch's own clip
    optimizer.zero_grad()
    loss(net, 9).backward()
    other = copy.deepcopy(net)
    for p, q in zip(net.parameters(), other.parameters(), strict=True):
        q.grad = p.grad.clone()
    th.testing.assert_close(
        clip_grad_norm_(net.parameters(), 0.01), th.nn.utils.clip_grad_norm_(other.parameters(), 0.01)
    )
    for p, q in zip(net.parameters(), other.parameters(), strict=True):
        assert th.equal(p.grad, q.grad)


@pytest.mark.parametrize("split_head", [False, True])
def test_clip_and_step_is_the_clip_then_the_step(split_head: bool) -> None:
    """One call on the flat buffers gives clip_grad_norm_ (of the whole, or of the parameters before
    the termination head and of the head apart) followed by step(), bit for bit."""
    _, _, net, flat = pair()
    _, _, twin, twin_flat = pair()
    params = list(twin.parameters())
    split = sum(p.numel() for p in params[:-2]) if split_head else None
    for k in range(4):
        for n, o in ((net, flat), (twin, twin_flat)):
            o.zero_grad()
            loss(n, 20 + k).backward()
        if k == 0:  # the first step lays the buffers out
            for n, o in ((net, flat), (twin, twin_flat)):
                clip_grad_norm_(n.parameters(), 0.05)
                o.step()
            continue
        assert flat.clip_and_step(0.05, split)
        for part in (params[:-2], params[-2:]) if split_head else (params,):
            clip_grad_norm_(part, 0.05)
        twin_flat.step()
        assert_same(net, twin)
        assert all(th.equal(p, q) for p, q in zip(net.parameters(), twin.parameters(), strict=True))


def test_clip_and_step_declines_what_it_cannot_do() -> None:
    net, optimizer, twin, flat = pair()
    assert not flat.clip_and_step(1.0)  # not laid out before its first step
    train(twin, flat, 1)
    assert flat.clip_and_step(1.0)
    with th.no_grad():
        twin.q_head.weight.data = twin.q_head.weight.data.clone()  # a replaced tensor: laid out again by step()
    assert not flat.clip_and_step(1.0)
