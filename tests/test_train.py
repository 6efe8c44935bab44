"""``hiem-train``: every shipped algorithm from the command line, checkpoints, and resuming an interrupted run."""

from __future__ import annotations

import io
import json
import re
import zipfile
from pathlib import Path

import pytest
import torch as th
import yaml

from hiem_sb3 import train
from hiem_sb3.common import evaluation
from hiem_sb3.common.metrics import METRIC_KEYS
from hiem_sb3.train import ALGOS, ResumableCheckpointCallback, algo_kwargs, hyperparams_file, load_hyperparams

from .conftest import tiny_spec

SMALL = {
    "off": {
        "learning_starts": 30,
        "buffer_size": 400,
        "train_freq": 10,
        "target_update_interval": 60,
        "learning_rate": "lin_1e-3",
        "policy_kwargs": "dict(net_arch=16)",
    },
    "dqn": {
        "learning_starts": 30,
        "buffer_size": 400,
        "train_freq": 10,
        "target_update_interval": 60,
        "frame_stack": 2,
        "policy_kwargs": "dict(features_extractor_kwargs=dict(hidden=16), net_arch=[])",
    },
    "a2c": {"n_steps": 5, "frame_stack": 2, "policy_kwargs": {"features_extractor_kwargs": {"hidden": 16}}},
}


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("scene") / "tiny.json"
    tiny_spec().save(path)
    return path


@pytest.fixture(autouse=True)
def one_thread():
    threads = th.get_num_threads()
    yield
    th.set_num_threads(threads)


def hyperparams(tmp_path: Path, algo: str) -> Path:
    path = tmp_path / f"{algo}.yml"
    family = algo if algo in ("dqn", "a2c") else "off"
    path.write_text(yaml.safe_dump({"ObjectSearch-v0": SMALL[family]}))
    return path


def command(scene: Path, tmp_path: Path, algo: str, out: Path, frames: int, *extra: str) -> list[str]:
    return [
        "--algo",
        algo,
        "--env-kwargs",
        f"scene:{scene}",
        "resolution:16",
        "max_episode_steps:30",
        "--frames",
        str(frames),
        "--hyperparams",
        str(hyperparams(tmp_path, algo)),
        "--out",
        str(out),
        "--eval-episodes",
        "2",
        *extra,
    ]


def policy_params(path: Path) -> dict[str, th.Tensor]:
    with zipfile.ZipFile(path) as z:
        return th.load(io.BytesIO(z.read("policy.pth")), weights_only=True)


def test_shipped_hyperparameters_are_the_authors() -> None:
    hp = load_hyperparams(hyperparams_file("hiem"), "ObjectSearch-v0")
    assert (hp["learning_rate"], hp["buffer_size"], hp["batch_size"]) == (1e-4, 10_000, 64)
    assert (hp["train_freq"], hp["target_update_interval"], hp["max_option_steps"]) == (100, 100_000, 25)
    assert hyperparams_file("h-dqn") == hyperparams_file("hiem")
    for algo in ALGOS:  # every shipped file resolves into constructor arguments of its algorithm
        config = train.TrainConfig(algo=algo, hyperparams=load_hyperparams(hyperparams_file(algo), "ObjectSearch-v0"))
        policy, kwargs, frame_stack = algo_kwargs(config)
        assert policy == "MultiInputPolicy" and frame_stack == 4 and "n_timesteps" not in kwargs
        if algo in ("dqn", "a2c"):
            assert kwargs["policy_kwargs"]["features_extractor_class"] is train.HIEMTrunkExtractor
        if algo in train.HIEM_VARIANTS:
            assert kwargs["variant"] == algo


@pytest.mark.parametrize("algo", ALGOS)
def test_every_algorithm_trains_evaluates_and_checkpoints(scene: Path, tmp_path: Path, algo: str, capsys) -> None:
    out = tmp_path / "run"
    extra = ("--eval-freq", "40", "--save-freq", "40", *(["--no-progress"] if algo != "hiem" else []))
    result = train.run(command(scene, tmp_path, algo, out, 100, *extra))
    # progress: not a terminal here, so a line at each tenth of the frames instead of SB3's bar
    progress = re.findall(r"hiem-train: (\d+) / 100 frames \((\d+)%\)", capsys.readouterr().out)
    assert progress == ([(str(k), str(k)) for k in range(10, 101, 10)] if algo == "hiem" else [])
    assert result["num_timesteps"] >= 100
    final = result["evaluations"][-1]  # the result is the evaluation at the last frame
    assert final["timesteps"] == result["num_timesteps"]
    assert (result["metrics"]["success_rate"], result["metrics"]["spl"]) == (final["success_rate"], final["spl"])
    assert len(result["evaluations"]) >= 2  # ObjectSearchEvalCallback every 40 frames
    for name in ("model.zip", "best_model.zip", "result.json", "config.yml", "episodes.json"):
        assert (out / name).is_file(), name
    assert json.loads((out / "eval" / "evaluations.json").read_text())
    assert list((out / "logs").glob("*/progress.csv"))
    latest = json.loads((out / "checkpoints" / "latest.json").read_text())
    # a checkpoint at the last frame (100 is not a multiple of --save-freq 40)
    assert latest["num_timesteps"] == result["num_timesteps"]
    assert (out / "checkpoints" / latest["checkpoint"] / "state.pkl").is_file()
    # the final result is an evaluation at the last frame, recorded with the others
    assert [e["timesteps"] for e in result["evaluations"]][-1] == result["num_timesteps"]
    last = {k: result["evaluations"][-1][k] for k in METRIC_KEYS}
    assert json.dumps(last) == json.dumps({k: result["metrics"][k] for k in METRIC_KEYS})  # (NaN-safe)
    config = yaml.safe_load((out / "config.yml").read_text())
    assert config["algo"] == algo and config["env_kwargs"]["resolution"] == 16


def _counting_episodes(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Count the evaluation episodes played from now on (every evaluation goes through _EpisodeRunner.run)."""
    played: list[int] = []
    run = evaluation._EpisodeRunner.run

    def counted(self, episode, index):
        played.append(index)
        return run(self, episode, index)

    monkeypatch.setattr(evaluation._EpisodeRunner, "run", counted)
    return played


def test_the_final_result_is_the_last_evaluation(
    scene: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    played = _counting_episodes(monkeypatch)
    extra = ("--eval-freq", "40", "--save-freq", "40", "--no-progress")
    result = train.run(command(scene, tmp_path, "hiem", tmp_path / "run", 120, *extra))
    printed = capsys.readouterr().out
    # the callback evaluated at 40, 80 and 120 (2 episodes each); the final result is its 120, not a fourth run
    assert [e["timesteps"] for e in result["evaluations"]] == [40, 80, 120]
    assert len(played) == 3 * 2
    assert printed.count("Eval at 120 steps") == 1
    spl_at_120 = re.findall(r"Eval at 120 steps: .*SPL (\d\.\d+)", printed)
    final = re.findall(r"final result, the evaluation at 120 frames on 2 episodes: SR [\d.]+, SPL (\d\.\d+)", printed)
    assert len(final) == 1 and final == spl_at_120 == [f"{result['metrics']['spl']:.3f}"], printed


def test_resume_on_a_finished_run_changes_nothing(scene: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    extra = ("--eval-freq", "40", "--save-freq", "40", "--no-progress")
    result = train.run(command(scene, tmp_path, "oc", out, 100, *extra))

    def snapshot() -> dict[str, bytes]:
        return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}

    before = snapshot()
    assert {"model.zip", "result.json"} <= before.keys()
    capsys.readouterr()
    again = train.run(["--out", str(out), "--resume", "--no-progress"])
    assert "is finished (100 of 100 frames" in capsys.readouterr().out
    assert again == result
    after = snapshot()
    assert after.keys() == before.keys()  # no new log folder, checkpoint or file
    assert all(after[name] == before[name] for name in before), [n for n in before if after[n] != before[n]]


def _interrupt_at(monkeypatch: pytest.MonkeyPatch, frames: int) -> None:
    """Make the next run stop with KeyboardInterrupt (as Ctrl-C would) once ``frames`` are done."""

    def on_step(self: ResumableCheckpointCallback) -> bool:
        if self.num_timesteps >= frames:
            raise KeyboardInterrupt
        return True

    monkeypatch.setattr(ResumableCheckpointCallback, "_on_step", on_step)


@pytest.mark.parametrize(
    ("algo", "vec_env"),
    [("hiem", ()), ("oc", ()), ("a2c", ()), ("hiem", ("--n-envs", "2", "--vec-env", "native"))],
    ids=["hiem", "oc", "a2c", "hiem-native"],
)
def test_an_interrupted_run_resumes_to_the_uninterrupted_one(
    scene: Path, tmp_path: Path, algo: str, vec_env: tuple[str, ...], monkeypatch: pytest.MonkeyPatch
) -> None:
    extra = ("--eval-freq", "60", "--save-freq", "60", "--save-replay-buffer", "--no-progress", "--seed", "3", *vec_env)
    whole = train.run(command(scene, tmp_path, algo, tmp_path / "whole", 180, *extra))
    out = tmp_path / "cut"
    with monkeypatch.context() as m:
        _interrupt_at(m, 150)  # mid-way, past the checkpoint at 120
        with pytest.raises(KeyboardInterrupt):
            train.run(command(scene, tmp_path, algo, out, 180, *extra))
    assert not (out / "result.json").exists()
    assert json.loads((out / "checkpoints" / "latest.json").read_text())["num_timesteps"] == 120
    # a kill while the next checkpoint was being written leaves a partial folder: it is ignored
    (out / "checkpoints" / ".tmp_000000000180").mkdir()
    (out / "checkpoints" / "ckpt_000000000180").mkdir()
    resumed = train.run(["--out", str(out), "--resume", "--no-progress"])
    assert resumed["resumed_from"] == 120 and resumed["num_timesteps"] == whole["num_timesteps"]
    # the same learning state and the same evaluations, bit for bit
    a, b = policy_params(tmp_path / "whole" / "model.zip"), policy_params(out / "model.zip")
    assert a.keys() == b.keys() and all(th.equal(a[k], b[k]) for k in a)
    assert resumed["metrics"] == whole["metrics"]
    assert resumed["evaluations"] == whole["evaluations"]


def test_resume_without_the_replay_buffer_finishes_the_budget(
    scene: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "cut"
    with monkeypatch.context() as m:
        _interrupt_at(m, 90)
        with pytest.raises(KeyboardInterrupt):
            train.run(command(scene, tmp_path, "dqn", out, 150, "--save-freq", "60", "--no-progress"))
    resumed = train.run(["--out", str(out), "--resume", "--no-progress"])
    assert resumed["resumed_from"] == 60 and resumed["num_timesteps"] == 150
