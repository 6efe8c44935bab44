"""A learner process beside the acting one (``HIEM(..., concurrent_learner=True)``).

On a machine with two cores, SB3's loop leaves one idle: it acts for ``train_freq`` steps, then
trains, then acts again. :class:`ConcurrentLearner` forks the algorithm at its first update of a
``learn`` call into a second process that does the gradient steps, while the first goes on acting.
At the end of each update period the acting process

1. draws and gathers the period's batches from its replay buffer, exactly as the serial loop
   would at this point (same draws from the same generator, in the same order), into shared
   memory (:meth:`~hiem_sb3.common.buffers.HIEMReplayBuffer.raw_sample`);
2. waits for the learner to finish the previous period's request and copies the learner's online
   weights into its own networks (shared memory too);
3. sends the new request (which of two batch slots, the learning rate, the settings the losses
   read, the target-network copies that fell due) and goes back to acting.

So a run is the serial run with the acting policy one update period (``train_freq`` steps of
every env) behind: the same sampling, the same updates, acted on one period later. Runs stay
reproducible (nothing depends on timing). The learner wraps the batches as tensors and does the
gradient steps; it never reads the replay buffer. The batches' uint8 maps are scaled to [0, 1]
(:func:`~hiem_sb3.common.buffers.scale_maps`, the same bits in either process) by whichever process
has time to spare: the acting process measures both processes' busy time each period and scales the
next period's maps itself where that shortens the period (:func:`scale_in_acting`; on a CPU whose
learner is the slower process, about 7% of its time), else leaves them to the learner. Acting one
period behind is not free everywhere: with ``train_freq=1`` on 8 studio envs it cost about 0.1 of
success rate over 3 seeds, while at the authors' cadence on the apartment no cost showed (docs/algorithms.md).

The acting process's optimisers and target networks are brought up to date when ``learn`` returns
(or is interrupted) and before every ``save`` (``get_parameters``). The learner needs ``fork``
(Linux, macOS), the CPU, and one torch thread per process (the default of this package). The two
batch slots take ``2 x gradient_steps x batch_size`` transitions of uint8 maps (43 MB at
``train_freq=25, gradient_steps=16, batch_size=64`` with 41 labels at 10 x 10) and room for them as
float32 (4x that; only the pages written take memory), checked against the memory available before
the fork.

The learner ends with the acting process, however that ends (a ``SIGKILL`` runs no clean-up):
it waits on a pipe whose other end only the acting process holds (so the acting process's death
is an end of file), checks that its parent is still the same as it waits, and on Linux the kernel
kills it when its parent dies, in the middle of an update too (``PR_SET_PDEATHSIG``). So it holds
its memory and the caller's stdout and stderr (a ``| tee``, a test runner) no longer than that.
"""

from __future__ import annotations

import ctypes
import mmap
import multiprocessing as mp
import os
import signal
import sys
import time
import traceback
from collections.abc import Iterator
from multiprocessing.connection import Connection
from typing import Any, Protocol

import numpy as np
import torch as th
from torch import nn

from hiem_envs.memory import check_memory
from hiem_sb3.common.buffers import scale_maps

#: batch slots in shared memory: the acting process fills one while the learner reads the other
N_SLOTS = 2
#: seconds between the waiting learner's checks that the acting process is still its parent
PARENT_POLL_S = 0.5
#: prctl's option "signal me when my parent dies" (linux/prctl.h)
PR_SET_PDEATHSIG = 1
#: the raw batch's uint8 maps, which either process may scale to [0, 1]
MAPS = ("seg", "depth", "channel")
#: where the maps are scaled: "auto" (the process with time to spare, measured each period),
#: "acting" or "learner" (always there; for tests and measurements)
SCALE_MAPS = "auto"


class LearnerHost(Protocol):
    """What :class:`ConcurrentLearner` needs of an algorithm (HIEM has it)."""

    policy: Any
    replay_buffer: Any

    def _gradient_steps(self, batches: Iterator[Any]) -> dict[str, list[float]]: ...

    def _update_targets(self) -> None: ...


def check_concurrent_learner(device: th.device) -> None:
    """Raise ``ValueError`` where a learner process cannot run: no ``fork``, or a GPU device.

    :param device: the algorithm's torch device
    """
    if "fork" not in mp.get_all_start_methods():
        raise ValueError("concurrent_learner=True needs the 'fork' start method (Linux or macOS); use False here")
    if th.device(device).type != "cpu":
        raise ValueError(
            f"concurrent_learner=True runs both processes on the CPU, got device {th.device(device)}; "
            "on a GPU use concurrent_learner=False"
        )


def _online(policy: Any) -> list[nn.Module]:
    return [online for online, _ in policy.network_pairs()]


def _parameter_slices(modules: list[nn.Module]) -> Iterator[tuple[th.Tensor, slice]]:
    """Each parameter of ``modules`` with its place in the flat shared weight tensor."""
    offset = 0
    for module in modules:
        for p in module.parameters():
            yield p, slice(offset, offset + p.numel())
            offset += p.numel()


@th.no_grad()
def _write_weights(modules: list[nn.Module], shared: th.Tensor) -> None:
    for p, place in _parameter_slices(modules):
        shared[place].copy_(p.reshape(-1))


@th.no_grad()
def _read_weights(modules: list[nn.Module], shared: th.Tensor) -> None:
    for p, place in _parameter_slices(modules):
        p.copy_(shared[place].view_as(p))


def _shared_array(shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    """A NumPy array in anonymous shared memory: a forked child sees the parent's writes."""
    size = max(int(np.prod(shape)) * dtype.itemsize, 1)
    return np.frombuffer(mmap.mmap(-1, size), dtype=dtype, count=int(np.prod(shape))).reshape(shape)


class _Slot:
    """Room for ``n_batches`` raw batches (:meth:`HIEMReplayBuffer.raw_sample`) in shared memory.

    The maps have room twice: as uint8, for the learner to scale to [0, 1] just before each
    gradient step, and as float32, for batches that the acting process scaled already. Only the
    pages written take memory, so a slot used one way only holds that way's bytes.
    """

    def __init__(self, layout: dict[str, tuple[tuple[int, ...], np.dtype]], n_batches: int) -> None:
        self.n_batches = n_batches
        self.arrays = {name: _shared_array((n_batches, *shape), dtype) for name, (shape, dtype) in layout.items()}
        self.scaled = {
            name: _shared_array((n_batches, *shape), dtype) for name, (shape, dtype) in self._scaled(layout).items()
        }

    @staticmethod
    def _scaled(layout: dict[str, tuple[tuple[int, ...], np.dtype]]) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """The float32 room of the layout's uint8 maps."""
        return {
            name: (shape, np.dtype(np.float32))
            for name, (shape, dtype) in layout.items()
            if name in MAPS and np.dtype(dtype) == np.uint8
        }

    @classmethod
    def nbytes(cls, layout: dict[str, tuple[tuple[int, ...], np.dtype]], n_batches: int) -> int:
        """Bytes of a slot of ``n_batches`` batches of this layout, scaled maps included."""
        both = [*layout.values(), *cls._scaled(layout).values()]
        return sum(n_batches * int(np.prod(shape)) * np.dtype(dtype).itemsize for shape, dtype in both)

    def write(self, k: int, raw: dict[str, np.ndarray], scale: bool = False) -> None:
        """Batch ``k`` of a request; with ``scale``, its maps scaled to [0, 1] here (:func:`scale_maps`)."""
        for name, value in raw.items():
            if scale and name in self.scaled:
                scale_maps(value, out=self.scaled[name][k])
            else:
                self.arrays[name][k] = value

    def read(self, k: int, scaled: bool = False) -> dict[str, np.ndarray]:
        """Batch ``k``; ``scaled``: as :meth:`write` with ``scale`` left it."""
        return {
            name: (self.scaled[name] if scaled and name in self.scaled else array)[k]
            for name, array in self.arrays.items()
        }


def scale_in_acting(acting_s: float, learner_s: float, acting_cost_s: float, learner_cost_s: float) -> bool:
    """Whether the acting process should scale a period's maps: the period (the slower of the two
    processes) is shorter so.

    :param acting_s: the acting process's busy seconds in a period, without scaling maps
    :param learner_s: the learner's busy seconds in a request, without scaling maps
    :param acting_cost_s: what scaling a request's maps costs the acting process
    :param learner_cost_s: what it costs the learner
    """
    return max(acting_s + acting_cost_s, learner_s) < max(acting_s, learner_s + learner_cost_s)


class _Timing:
    """Both processes' busy seconds of the last period, each without scaling maps, and what scaling
    a request's maps cost each of them when it last did (for :func:`scale_in_acting`)."""

    def __init__(self) -> None:
        self.acting_s: float | None = None
        self.learner_s: float | None = None
        self.acting_cost_s: float | None = None
        self.learner_cost_s: float | None = None
        self.period_start: float | None = None  # when the acting process sent its last request
        self.waited_s = 0.0  # how long it has waited for the learner since

    def scale_here(self) -> bool:
        if SCALE_MAPS != "auto":
            return SCALE_MAPS == "acting"
        if self.acting_s is None or self.learner_s is None or self.learner_cost_s is None:
            return False  # nothing measured yet: as before, the learner scales
        acting_cost = self.learner_cost_s if self.acting_cost_s is None else self.acting_cost_s
        return scale_in_acting(self.acting_s, self.learner_s, acting_cost, self.learner_cost_s)

    def learner_done(self, busy_s: float, scale_s: float, scaled_by_learner: bool) -> None:
        self.learner_s = busy_s - scale_s
        if scaled_by_learner:
            self.learner_cost_s = scale_s

    def acting_done(self, now: float, scale_s: float, cost: bool) -> None:
        """A period of the acting process ends: its request is sent at ``now``, after ``scale_s``
        seconds of scaling maps, which are what scaling costs it where ``cost``."""
        if self.period_start is not None:
            self.acting_s = now - self.period_start - self.waited_s - scale_s
        if cost:
            self.acting_cost_s = scale_s
        self.period_start, self.waited_s = now, 0.0


def _full_state(model: LearnerHost) -> dict[str, Any]:
    return {
        "policy": model.policy.state_dict(),
        "optimizers": [o.state_dict() for o in model.policy.optimizers()],
    }


def _batches(
    model: Any, slot: _Slot, raw: list[dict[str, np.ndarray]] | None, n: int, scaled: bool, spent: list[float]
) -> Iterator[Any]:
    """A request's batches as tensors; the seconds their wrapping (and scaling) took are added to ``spent[0]``."""
    buffer = model.replay_buffer
    for k in range(n):
        start = time.perf_counter()
        batch = buffer.samples_from_raw(raw[k] if raw is not None else slot.read(k, scaled))
        spent[0] += time.perf_counter() - start
        yield batch


def _die_with_parent(parent: int) -> None:
    """Have the kernel kill this process when its parent dies (Linux; elsewhere nothing).

    The signal comes when the thread that forked this process ends: ``learn`` forks and closes the
    learner in its own thread, which outlives it.

    :param parent: the pid of the acting process (if it died already, this process ends here)
    """
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):  # no prctl in this libc: the pipe and the parent checks remain
            pass
    if os.getppid() != parent:  # it died before the signal was set
        os._exit(0)


def _next_message(conn: Connection, parent: int) -> tuple[Any, ...] | None:
    """The acting process's next request, or None once it is gone (its pipe closed, or this process
    re-parented).

    :param conn: the learner's end of the pipe
    :param parent: the pid of the acting process
    """
    while not conn.poll(PARENT_POLL_S):
        if os.getppid() != parent:
            return None
    try:
        return conn.recv()
    except EOFError:
        return None


def _serve(model: Any, conn: Connection, shared: th.Tensor, slots: list[_Slot], parent: int) -> None:
    """The learner's loop (in the forked child)."""
    model._learner = None
    modules = _online(model.policy)
    try:
        while (message := _next_message(conn, parent)) is not None:
            kind = message[0]
            if kind == "train":
                _, slot, raw, n_batches, settings, lr, target_updates, scaled = message
                start, spent = time.perf_counter(), [0.0]
                for name, value in settings.items():
                    setattr(model, name, value)
                for optimizer in model.policy.optimizers():
                    for group in optimizer.param_groups:
                        group["lr"] = lr
                for _ in range(target_updates):
                    model._update_targets()
                logs = model._gradient_steps(_batches(model, slots[slot], raw, n_batches, scaled, spent))
                _write_weights(modules, shared)
                conn.send(("done", (logs, time.perf_counter() - start, spent[0], not scaled)))
            elif kind == "state":
                conn.send(("state", _full_state(model)))
            else:  # "stop"
                conn.send(("stopped", None))
                return
    except (BrokenPipeError, ConnectionResetError):
        return  # the acting process is gone: nobody to answer
    except Exception:
        conn.send(("error", traceback.format_exc()))


def _child(
    model: Any, conn: Connection, parent_conn: Connection, parent: int, shared: th.Tensor, slots: list[_Slot]
) -> None:
    try:
        # the fork's copy of the acting process's end: while this process held it, the acting process's
        # death closed no pipe, and this process waited for a request forever
        parent_conn.close()
        _die_with_parent(parent)
        # Ctrl-C reaches the whole process group: the acting process handles it and then asks for
        # this process's state, so the learner must outlive it
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        th.set_num_threads(1)
        _serve(model, conn, shared, slots, parent)
    finally:
        conn.close()
        os._exit(0)  # the fork's copies of envs and loggers are the parent's: no clean-up here


class ConcurrentLearner:
    """The learner process of one ``learn`` call (see the module docstring).

    :param model: the algorithm, forked as it is now (its networks and optimisers are the learner's start)
    :param gradient_steps: batches per request that the shared slots hold (a request with more
        sends its batches through the pipe instead)
    :param batch_size: transitions per batch
    """

    def __init__(self, model: LearnerHost, gradient_steps: int, batch_size: int) -> None:
        context = mp.get_context("fork")
        self._modules = _online(model.policy)
        self._shared = th.zeros(sum(p.numel() for m in self._modules for p in m.parameters())).share_memory_()
        layout = model.replay_buffer.raw_layout(batch_size)
        buffer = model.replay_buffer
        check_memory(
            lambda gradient_steps, batch_size: N_SLOTS * _Slot.nbytes(buffer.raw_layout(batch_size), gradient_steps),
            {"gradient_steps": max(gradient_steps, 1), "batch_size": batch_size},
            f"the concurrent learner's {N_SLOTS} batch slots in shared memory",
        )
        self.batch_size = batch_size
        self._slots = [_Slot(layout, max(gradient_steps, 1)) for _ in range(N_SLOTS)]
        self._next_slot = 0
        self._timing = _Timing()
        self._scaled_slots: set[int] = set()  # slots whose float pages the acting process has touched
        self._conn, child_conn = context.Pipe()
        self._pending = False
        self._broken = False  # the learner failed or vanished: nothing more to ask of it
        self._process = context.Process(
            target=_child,
            args=(model, child_conn, self._conn, os.getpid(), self._shared, self._slots),
            daemon=True,
        )
        self._process.start()
        child_conn.close()

    def _receive(self, expected: str) -> Any:
        try:
            kind, payload = self._conn.recv()
        except EOFError as error:
            self._broken = True
            self._process.join(timeout=5)
            code = self._process.exitcode
            raise RuntimeError(f"the learner process ended unexpectedly (exit code {code})") from error
        if kind == "error":
            self._broken = True
            raise RuntimeError(f"the learner process failed:\n{payload}")
        assert kind == expected, (kind, expected)
        return payload

    def collect(self, model: LearnerHost) -> dict[str, list[float]] | None:
        """Wait for the request in flight and copy its weights into ``model``'s online networks.

        :param model: the acting algorithm
        :return: the request's losses (None when none was in flight)
        """
        if not self._pending:
            return None
        start = time.perf_counter()
        logs, busy_s, scale_s, scaled_by_learner = self._receive("done")
        self._timing.waited_s += time.perf_counter() - start
        self._timing.learner_done(busy_s, scale_s, scaled_by_learner)
        self._pending = False
        _read_weights(self._modules, self._shared)
        return logs

    def step(
        self,
        model: LearnerHost,
        gradient_steps: int,
        batch_size: int,
        lr: float,
        settings: dict[str, Any],
        target_updates: int,
    ) -> dict[str, list[float]] | None:
        """One update period: draw its batches, collect the request in flight, send the new one.

        :param model: the acting algorithm
        :param gradient_steps: gradient steps of the period
        :param batch_size: transitions per batch
        :param lr: learning rate of every optimiser
        :param settings: attributes of the algorithm that the losses read, set in the learner first
        :param target_updates: target-network updates that fell due since the last request
        :return: the previous request's losses (None at the first)
        """
        slot, fits = self._next_slot, gradient_steps <= self._slots[0].n_batches and batch_size == self.batch_size
        # the slot's last reader (the request before the one in flight) was collected already
        raw: list[dict[str, np.ndarray]] | None = None if fits else []
        scale = fits and self._timing.scale_here()
        scale_s = 0.0
        for k in range(gradient_steps):
            batch = model.replay_buffer.raw_sample(batch_size)
            if raw is None:
                start = time.perf_counter()
                self._slots[slot].write(k, batch, scale)
                scale_s += time.perf_counter() - start if scale else 0.0
            else:
                raw.append(batch)
        logs = self.collect(model)
        # a slot's first scaling also faults in its float pages: not what scaling costs from then on
        self._timing.acting_done(time.perf_counter(), scale_s, scale and slot in self._scaled_slots)
        if scale:
            self._scaled_slots.add(slot)
        self._conn.send(("train", slot, raw, gradient_steps, settings, lr, target_updates, scale))
        self._pending = True
        self._next_slot = (slot + 1) % N_SLOTS
        return logs

    def pull_state(self, model: LearnerHost) -> dict[str, list[float]] | None:
        """Bring ``model``'s networks, targets and optimisers to the learner's state (the request in
        flight finished first).

        :param model: the acting algorithm
        :return: the losses of the request that was in flight (None if none was)
        """
        logs = self.collect(model)
        self._conn.send(("state",))
        state = self._receive("state")
        model.policy.load_state_dict(state["policy"])
        for optimizer, optimizer_state in zip(model.policy.optimizers(), state["optimizers"], strict=True):
            optimizer.load_state_dict(optimizer_state)
        return logs

    def close(self, model: LearnerHost | None = None) -> dict[str, list[float]] | None:
        """Finish: pull the learner's state into ``model`` (unless None) and end the process.

        :param model: the acting algorithm, or None to end the process without pulling its state
            (after a failure of the learner nothing is pulled)
        :return: the losses of the request that was in flight (None if none was)
        """
        logs = None
        try:
            if model is not None and not self._broken:
                logs = self.pull_state(model)
            if not self._broken:
                self._conn.send(("stop",))
                self._receive("stopped")
        finally:
            self._conn.close()
            self._process.join(timeout=10)
            if self._process.is_alive():
                self._process.kill()
                self._process.join()
        return logs


__all__ = ["ConcurrentLearner", "LearnerHost", "check_concurrent_learner"]
