"""``hiem-reproduce --resume``: a run killed after a checkpoint and resumed ends exactly as the run that
was never interrupted (results, learning curve, parameters), at one cut or at several, across stages."""

from __future__ import annotations

import json
import os
import shutil
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th

from hiem_sb3 import HIEM, make_vec_env, reproduce
from hiem_sb3.common.checkpoints import ResumableCheckpointCallback, set_vec_env_state, vec_env_state
from hiem_sb3.reproduce import VecHistory

from .conftest import tiny_spec

pytest.importorskip("hiem_envs")

#: the staged chain proxy (400 frames) -> h-DQN (800) -> HIEM (1200), checkpoints every 200 frames, 3 fixed episodes
COMMAND = ["--quick", "--methods", "hiem", "--frames", "1200", "--episodes", "3"]
STAGES = ("proxy", "h-dqn", "hiem")
#: what differs between two runs of the same training: the clock
WALL = ("train_wall_s", "eval_wall_s", "wall_s")


def killed_after_checkpoint(out: Path, key: str, frames: int, *extra: str) -> int:
    """``hiem-reproduce`` in a forked process group that is killed (SIGKILL: no clean-up, a concurrent
    learner with it) once the run of ``key`` has passed ``frames`` frames; returns the exit code."""
    if not hasattr(os, "fork"):
        pytest.skip("needs os.fork")
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            os.setpgid(0, 0)

            def on_step(self: ResumableCheckpointCallback) -> bool:
                if self.folder.parent.parent.name == key and self.num_timesteps >= frames:
                    os.killpg(0, signal.SIGKILL)
                return True

            ResumableCheckpointCallback._on_step = on_step  # type: ignore[method-assign]
            reproduce.run([*COMMAND, "--out", str(out), *extra])
        finally:
            os._exit(0)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


def without_wall(value: Any) -> Any:
    """A result with its wall times left out (recursively)."""
    if isinstance(value, dict):
        return {k: without_wall(v) for k, v in value.items() if k not in WALL}
    if isinstance(value, list):
        return [without_wall(v) for v in value]
    return value


def result(out: Path, key: str) -> dict[str, Any]:
    return json.loads((out / "methods" / key / "seed0" / "result.json").read_text())


def assert_same_run(a: Path, b: Path, key: str) -> None:
    """The same metrics, curve, everything but the clock, and the same parameters, bit for bit."""
    ra, rb = result(a, key), result(b, key)
    assert ra["metrics"] == rb["metrics"] and ra["curve"] and len(ra["curve"]) == len(rb["curve"])
    assert without_wall(ra) == without_wall(rb), key
    pa = HIEM.load(a / "methods" / key / "seed0" / "model.zip", device="cpu").policy.state_dict()
    pb = HIEM.load(b / "methods" / key / "seed0" / "model.zip", device="cpu").policy.state_dict()
    assert pa.keys() == pb.keys() and all(th.equal(pa[k], pb[k]) for k in pa), key
    assert not (b / "methods" / key / "seed0" / "checkpoints").exists()  # a finished run's are removed


def test_a_vec_env_state_brings_back_the_episodes_and_generators() -> None:
    def venv(seed: int) -> VecHistory:
        kwargs = {"scene": tiny_spec(), "resolution": 16, "max_episode_steps": 8}
        return VecHistory(make_vec_env("ObjectSearch-v0", n_envs=3, seed=seed, env_kwargs=kwargs))

    actions = np.random.default_rng(0).integers(6, size=(40, 3))
    a = venv(0)
    a.reset()
    for act in actions[:10]:
        a.step(act)
    state = vec_env_state(a)
    assert state is not None and len(state) == 2  # the frame stacks, and the native vector env's episodes
    b = venv(7)  # other seeds, never reset: all of it comes from the state
    set_vec_env_state(b, state)
    ended = 0
    for act in actions[10:]:  # episodes of at most 8 steps: the autoresets draw from the restored generators
        obs_a, rewards_a, dones_a, infos_a = a.step(act)
        obs_b, rewards_b, dones_b, infos_b = b.step(act)
        assert all(np.array_equal(obs_a[k], obs_b[k]) for k in obs_a)
        assert np.array_equal(rewards_a, rewards_b) and np.array_equal(dones_a, dones_b)
        assert [i["pose"] for i in infos_a] == [i["pose"] for i in infos_b]
        assert [i["target_name"] for i in infos_a] == [i["target_name"] for i in infos_b]
        ended += int(dones_a.sum())
    assert ended >= 6
    a.close()
    b.close()


@pytest.fixture(scope="module")
def straight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("straight")
    reproduce.run([*COMMAND, "--out", str(out)])
    return out


def test_a_run_killed_after_a_checkpoint_resumes_to_the_uninterrupted_one(straight: Path, tmp_path: Path) -> None:
    out = tmp_path / "cut"
    (out / "methods").mkdir(parents=True)
    for name in ("settings.json", "episodes.json"):
        shutil.copy(straight / name, out / name)
    for key in ("proxy", "h-dqn"):  # finished stages: skipped on resume
        shutil.copytree(straight / "methods" / key, out / "methods" / key)
    assert (
        killed_after_checkpoint(out, "hiem", 780) == -signal.SIGKILL
    )  # past the checkpoint at 600 and the evaluation at 720
    folder = out / "methods" / "hiem" / "seed0"
    assert json.loads((folder / "checkpoints" / "latest.json").read_text())["num_timesteps"] == 600
    points = [json.loads(line) for line in (folder / "curve.jsonl").read_text().splitlines()]
    assert points and points[-1]["timesteps"] > 600  # an evaluation after the checkpoint, lost with the kill
    summary = reproduce.run([*COMMAND, "--out", str(out), "--resume"])
    assert_same_run(straight, out, "hiem")
    lines = [json.loads(line) for line in (folder / "curve.jsonl").read_text().splitlines()]
    assert without_wall(lines) == without_wall(result(straight, "hiem")["curve"])  # the curve file, rewritten
    whole = json.loads((straight / "results.json").read_text())["results"]["hiem"]
    assert without_wall(summary["results"]["hiem"]) == without_wall(whole)


def test_cuts_at_several_checkpoints_and_stages_resume_to_the_uninterrupted_run(straight: Path, tmp_path: Path) -> None:
    out = tmp_path / "cuts"
    assert killed_after_checkpoint(out, "h-dqn", 500) == -signal.SIGKILL  # mid h-DQN, past its checkpoint at 400
    assert result(out, "proxy") and not (out / "methods" / "h-dqn" / "seed0" / "result.json").exists()
    assert (
        killed_after_checkpoint(out, "hiem", 1050, "--resume") == -signal.SIGKILL
    )  # h-DQN resumes and ends, HIEM is cut
    assert json.loads((out / "methods" / "hiem" / "seed0" / "checkpoints" / "latest.json").read_text()) == {
        "checkpoint": "ckpt_000000001000",
        "num_timesteps": 1000,
    }
    reproduce.run([*COMMAND, "--out", str(out), "--resume"])
    for key in STAGES:
        assert_same_run(straight, out, key)


def test_a_concurrent_learner_run_resumes_to_the_uninterrupted_one(tmp_path: Path) -> None:
    # the acting process waits for each update period's request: nothing depends on timing
    learner = ("--concurrent-learner",)
    whole, out = tmp_path / "whole", tmp_path / "cut"
    reproduce.run([*COMMAND, "--out", str(whole), *learner])
    assert killed_after_checkpoint(out, "hiem", 780, *learner) == -signal.SIGKILL
    reproduce.run([*COMMAND, "--out", str(out), "--resume", *learner])
    for key in STAGES:
        assert_same_run(whole, out, key)
