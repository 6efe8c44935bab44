"""HIEM(concurrent_learner=True): the learner process's updates, its mirrored buffer, its state."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

from hiem_sb3 import HIEM
from hiem_sb3.common import concurrent
from hiem_sb3.common.concurrent import check_concurrent_learner
from tests.test_hiem import FakeObjectSearchEnv, small_model


def vec_model(**kwargs: Any) -> HIEM:
    return small_model(make_vec_env(FakeObjectSearchEnv, n_envs=2, seed=0), **kwargs)


def parameters(model: HIEM) -> list[th.Tensor]:
    pairs = model.policy.network_pairs()
    return [p.detach().clone() for online, target in pairs for p in (*online.parameters(), *target.parameters())]


def steps_taken(model: HIEM) -> list[float]:
    """The high level's optimiser steps, per parameter (it learns at every gradient step)."""
    return [float(s["step"]) for s in model.policy.optimizer_high.state_dict()["state"].values()]


class Interrupt(BaseCallback):
    """Raises KeyboardInterrupt at ``at`` frames."""

    def __init__(self, at: int) -> None:
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        if self.num_timesteps == self.at:
            raise KeyboardInterrupt
        return True


def test_the_learner_trains_and_hands_its_state_back() -> None:
    serial, parallel = vec_model(), vec_model(concurrent_learner=True)
    start = parameters(parallel)
    serial.learn(600)
    parallel.learn(600)
    assert parallel._learner is None and not mp.active_children(), "the learner process is still there"
    assert parallel._n_updates == serial._n_updates > 0
    # every gradient step was taken (by the learner) and its optimiser state came back
    assert steps_taken(parallel) and set(steps_taken(parallel)) == {float(serial._n_updates)}
    changed = [not th.equal(a, b) for a, b in zip(start, parameters(parallel), strict=True)]
    assert all(changed[:4]), "the high level's first layers did not learn"
    # the same data and updates, acted on one update period later: not the serial parameters
    assert any(not th.equal(a, b) for a, b in zip(parameters(serial), parameters(parallel), strict=True))
    parallel.learn(200, reset_num_timesteps=False)  # a second learn forks a new learner
    assert parallel._n_updates > serial._n_updates and not mp.active_children()


def test_the_first_update_is_the_serial_one_bit_for_bit() -> None:
    # until the first update both runs act alike (the same weights); the learner then trains on
    # the batches the serial loop draws, and hands its networks and optimisers back
    serial = vec_model(gradient_steps=3).learn(56)  # 2 envs x train_freq 4: one update period
    parallel = vec_model(gradient_steps=3, concurrent_learner=True).learn(56)
    assert serial._n_updates == parallel._n_updates == 3
    for a, b in zip(parameters(serial), parameters(parallel), strict=True):
        assert th.equal(a, b)
    for o, p in zip(serial.policy.optimizers(), parallel.policy.optimizers(), strict=True):
        for x, y in zip(o.state_dict()["state"].values(), p.state_dict()["state"].values(), strict=True):
            assert th.equal(x["square_avg"], y["square_avg"]) and float(x["step"]) == float(y["step"])


def test_concurrent_runs_are_reproducible() -> None:
    a = vec_model(concurrent_learner=True).learn(500)  # (a model seeds the global generators when built)
    b = vec_model(concurrent_learner=True).learn(500)
    for x, y in zip(parameters(a), parameters(b), strict=True):
        assert th.equal(x, y)


def test_a_save_during_learn_has_the_learners_state(tmp_path: Any) -> None:
    model = vec_model(concurrent_learner=True)

    class SaveAt(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == 400:
                self.model.save(tmp_path / "mid.zip")
                self.updates = self.model._n_updates  # type: ignore[attr-defined]
            return True

    saver = SaveAt()
    model.learn(600, callback=saver)
    loaded = HIEM.load(tmp_path / "mid.zip")
    assert set(steps_taken(loaded)) == {float(saver.updates)} and saver.updates > 0
    assert loaded._learner is None and loaded.concurrent_learner


def test_an_interrupted_learn_ends_the_learner_and_keeps_its_updates() -> None:
    model = vec_model(concurrent_learner=True)
    with pytest.raises(KeyboardInterrupt):
        model.learn(600, callback=Interrupt(at=300))
    assert model._learner is None and not mp.active_children()
    assert set(steps_taken(model)) == {float(model._n_updates)} and model._n_updates > 0
    model.learn(100, reset_num_timesteps=False)  # and it can go on


def test_a_failing_learner_raises_in_the_acting_process(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(self: HIEM, batches: Any) -> dict[str, list[float]]:
        raise ArithmeticError("a loss went wrong")

    monkeypatch.setattr(HIEM, "_gradient_steps", boom)  # the forked learner inherits it
    model = vec_model(concurrent_learner=True)
    with pytest.raises(RuntimeError, match="the learner process failed(.|\n)*a loss went wrong"):
        model.learn(600)
    assert model._learner is None and not mp.active_children()


def test_where_no_learner_process_can_run(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match="concurrent_learner=True runs both processes on the CPU"):
        check_concurrent_learner(th.device("cuda"))
    monkeypatch.setattr(concurrent.mp, "get_all_start_methods", lambda: ["spawn"])
    with pytest.raises(ValueError, match="'fork' start method"):
        vec_model(concurrent_learner=True)


def test_batch_slots_too_large_for_memory_are_refused_before_the_fork(monkeypatch: pytest.MonkeyPatch) -> None:
    model = vec_model(concurrent_learner=True, gradient_steps=2000)
    model.learn(48)  # the buffer and networks exist; no update yet (learning_starts 50)
    monkeypatch.setenv("HIEM_MEMORY_LIMIT", "400MB")
    with pytest.raises(MemoryError, match=r"gradient_steps=2000.*batch slots.*the largest gradient_steps that fits"):
        model.learn(200, reset_num_timesteps=False)
    assert model._learner is None and not mp.active_children()
    monkeypatch.delenv("HIEM_MEMORY_LIMIT")
    model.gradient_steps = 2
    model.learn(100, reset_num_timesteps=False)  # and it goes on


CTRL_C_SCRIPT = """
import multiprocessing as mp, signal, time
signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal (a background job inherits SIG_IGN)
from stable_baselines3.common.callbacks import BaseCallback
from tests.test_concurrent import steps_taken, vec_model

class Ready(BaseCallback):
    def _on_step(self):
        if self.num_timesteps == 300:
            print("ready", flush=True)
            time.sleep(60)  # Ctrl-C arrives here
        return True

model = vec_model(concurrent_learner=True)
try:
    model.learn(100_000, callback=Ready())
except KeyboardInterrupt:
    print("interrupted", model._n_updates, sorted(set(steps_taken(model))), len(mp.active_children()), flush=True)
"""


def test_ctrl_c_reaches_the_acting_process_and_the_learners_state_comes_back() -> None:
    # SIGINT goes to the whole process group, the learner included: it must ignore it
    root = Path(__file__).resolve().parent.parent
    with subprocess.Popen(
        [sys.executable, "-c", CTRL_C_SCRIPT], cwd=root, stdout=subprocess.PIPE, text=True, start_new_session=True
    ) as child:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        os.killpg(child.pid, signal.SIGINT)
        try:
            out, _ = child.communicate(timeout=120)
        finally:
            if child.poll() is None:
                os.killpg(child.pid, signal.SIGKILL)
    words = out.split()
    assert words[0] == "interrupted", out
    updates = int(words[1])
    assert updates > 0 and out.split(maxsplit=2)[2].startswith(f"[{float(updates)}] 0"), out


PARENT_KILL_SCRIPT = """
import os, sys, time
from stable_baselines3.common.callbacks import BaseCallback
from hiem_sb3 import HIEM
from hiem_sb3.common import concurrent
from tests.test_concurrent import vec_model

def busy(self, batches):  # in the learner: an update that does not end
    print(os.getpid(), flush=True)
    time.sleep(120)

class Ready(BaseCallback):  # in the acting process, while the learner waits for the next request
    def _on_step(self):
        if self.num_timesteps == 300:
            print(self.model._learner._process.pid, flush=True)
            time.sleep(120)  # the hard kill arrives here
        return True

callback = None
if sys.argv[1] == "busy":  # only the parent-death signal can end the learner
    HIEM._gradient_steps = busy
else:  # only the closed pipe can tell the waiting learner
    concurrent._die_with_parent = lambda parent: None
    concurrent.PARENT_POLL_S = 3600.0
    callback = Ready()
vec_model(concurrent_learner=True).learn(100_000, callback=callback)
"""


def process_state(pid: int) -> str | None:
    """The state letter of process ``pid`` in /proc (Z: a zombie), None once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return None
    return stat.rsplit(")", 1)[1].split()[0]  # after the command name, which may hold spaces


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc; the parent-death signal is Linux's")
@pytest.mark.parametrize("how", ["busy", "waiting"])
def test_a_hard_killed_acting_process_takes_its_learner_along(how: str) -> None:
    # a SIGKILL runs no clean-up in the acting process: the learner must end by itself (mid-update:
    # by the parent-death signal; waiting for a request: at the closed pipe) instead of living on,
    # holding memory and the caller's stdout (a `| tee` would hang)
    root = Path(__file__).resolve().parent.parent
    with subprocess.Popen(
        [sys.executable, "-c", PARENT_KILL_SCRIPT, how],
        cwd=root,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    ) as child:
        assert child.stdout is not None
        try:
            learner = int(child.stdout.readline())
            assert process_state(learner) not in (None, "Z"), "the learner is not running"
            os.kill(child.pid, signal.SIGKILL)  # the acting process only
            child.wait(timeout=30)
            deadline = time.monotonic() + 10
            # an orphan goes to init (or a subreaper), which reaps it: gone, or a zombie until then
            while (state := process_state(learner)) not in (None, "Z") and time.monotonic() < deadline:
                time.sleep(0.1)
            assert state in (None, "Z"), f"the learner outlived the acting process (state {state})"
            child.stdout.read()  # and the caller's pipe closed (EOF): nothing holds it any more
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.pid, signal.SIGKILL)  # the learner, on a failure


def test_the_waiting_learner_stops_once_re_parented(monkeypatch: pytest.MonkeyPatch) -> None:
    # the check that needs neither the death signal nor the pipe's end (another fork may hold it)
    monkeypatch.setattr(concurrent, "PARENT_POLL_S", 0.01)
    ours, theirs = mp.Pipe()
    theirs.send(("stop",))
    assert concurrent._next_message(ours, parent=os.getppid()) == ("stop",)
    assert concurrent._next_message(ours, parent=os.getppid() + 1) is None  # no message: it checks the parent
    theirs.close()
    assert concurrent._next_message(ours, parent=os.getppid()) is None  # the pipe's end


class LaggedHIEM(HIEM):
    """Serial HIEM that acts with the weights of one update period before, in one process.

    What the concurrent learner should be, bit for bit: the same draws and updates in the same
    order, the acting networks one request behind, and the target copies that fall due made with
    the learning weights at the next update.
    """

    def _setup_model(self) -> None:
        super()._setup_model()
        self._learning: list[th.Tensor] | None = None
        self._lagged_targets = 0

    def _online_tensors(self) -> list[th.Tensor]:
        return [p for online, _ in self.policy.network_pairs() for p in online.parameters()]

    def _load(self, tensors: list[th.Tensor]) -> None:
        with th.no_grad():
            for p, value in zip(self._online_tensors(), tensors, strict=True):
                p.copy_(value)

    def _snapshot(self) -> list[th.Tensor]:
        return [p.detach().clone() for p in self._online_tensors()]

    def _on_step(self) -> None:
        updates = self._update_targets
        self._update_targets = lambda: setattr(self, "_lagged_targets", self._lagged_targets + 1)  # type: ignore[method-assign]
        try:
            super()._on_step()
        finally:
            self._update_targets = updates  # type: ignore[method-assign]

    def _catch_up(self) -> None:
        if self._learning is not None:
            self._load(self._learning)  # the learning weights back
        for _ in range(self._lagged_targets):
            self._update_targets()
        self._lagged_targets = 0

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self._catch_up()
        acting = self._snapshot()  # what the learner had finished when this request was sent
        super().train(gradient_steps, batch_size)
        self._learning = self._snapshot()
        self._load(acting)

    def learn(self, *args: Any, **kwargs: Any) -> LaggedHIEM:
        try:
            return super().learn(*args, **kwargs)
        finally:
            self._catch_up()
            self._learning = None


@pytest.mark.parametrize("scale_maps", ["learner", "acting", "auto"])
def test_the_concurrent_learner_is_the_serial_loop_acting_one_period_behind_bit_for_bit(
    scale_maps: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # wherever the batches' maps are scaled to [0, 1] (the acting process or the learner), the same bits
    monkeypatch.setattr(concurrent, "SCALE_MAPS", scale_maps)
    scaled: list[bool] = []
    write = concurrent._Slot.write

    def counted_write(self: Any, k: int, raw: dict[str, Any], scale: bool = False) -> None:
        scaled.append(scale)
        write(self, k, raw, scale)

    monkeypatch.setattr(concurrent._Slot, "write", counted_write)
    small = {"learning_starts": 50, "train_freq": 4, "batch_size": 16, "target_update_interval": 100, "seed": 0}
    env = make_vec_env(FakeObjectSearchEnv, n_envs=2, seed=0)
    lagged = LaggedHIEM("CnnPolicy", env, policy_kwargs={"net_arch": 32}, **small).learn(600)  # small_model's settings
    parallel = vec_model(concurrent_learner=True).learn(600)
    assert lagged._n_updates == parallel._n_updates > 20
    for a, b in zip(parameters(lagged), parameters(parallel), strict=True):
        assert th.equal(a, b)
    if scale_maps != "auto":
        assert set(scaled) == {scale_maps == "acting"}


def test_a_slot_scaled_by_the_acting_process_gives_the_learners_batch_bit_for_bit() -> None:
    model = vec_model(learning_starts=50)
    model.learn(120)
    buffer = model.replay_buffer
    raw = buffer.raw_sample(8)
    assert any(raw[name].dtype == np.uint8 for name in concurrent.MAPS if name in raw)
    slot = concurrent._Slot(buffer.raw_layout(8), 2)
    slot.write(0, raw)
    slot.write(1, raw, scale=True)
    plain, scaled = buffer.samples_from_raw(slot.read(0)), buffer.samples_from_raw(slot.read(1, scaled=True))
    assert all(slot.read(1, scaled=True)[name].dtype == np.float32 for name in slot.scaled)
    for field, a, b in zip(plain._fields, plain, scaled, strict=True):
        assert a.dtype == b.dtype and th.equal(a, b), field


def test_the_acting_process_scales_the_maps_where_that_shortens_the_period() -> None:
    # the learner is the slower process (10 s against 7): scaling (1 s either side) belongs to the acting one
    assert concurrent.scale_in_acting(acting_s=7.0, learner_s=10.0, acting_cost_s=1.0, learner_cost_s=1.0)
    # the acting process is the slower one: the learner keeps it
    assert not concurrent.scale_in_acting(acting_s=10.0, learner_s=7.0, acting_cost_s=1.0, learner_cost_s=1.0)
    # the learner is slower, but scaling costs the acting process 4x as much: moving it makes the period longer
    assert not concurrent.scale_in_acting(acting_s=9.5, learner_s=10.0, acting_cost_s=2.0, learner_cost_s=0.5)
    timing = concurrent._Timing()
    assert not timing.scale_here(), "nothing measured: the learner scales, as before"
    timing.acting_done(now=0.0, scale_s=0.0, cost=False)
    timing.learner_done(busy_s=11.0, scale_s=1.0, scaled_by_learner=True)
    timing.waited_s = 3.0
    timing.acting_done(now=10.0, scale_s=0.0, cost=False)  # busy 10 - 3 = 7 s
    assert timing.acting_s == 7.0 and timing.learner_s == 10.0 and timing.scale_here()
