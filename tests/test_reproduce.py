"""The Table I reproduction (``hiem-reproduce``) end to end in its ``--quick`` mode, and resuming."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from hiem_sb3 import reproduce
from hiem_sb3.reproduce import FIGURE_METHODS, FULL, QUICK

pytest.importorskip("hiem_envs")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("reproduce")
    return out, reproduce.run(["--quick", "--out", str(out)])


def check_png(path: Path) -> None:
    assert path.exists(), path
    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 200
    assert float(img.std()) > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 5  # not a blank picture


def test_settings_in_one_place() -> None:
    assert list(FULL.methods) == [
        "oracle", "random", "a2c", "dqn", "oc", "h-dqn", "hiem-proxy", "hiem-low", "hiem-term", "hiem",
        "hiem-perception",
    ]  # fmt: skip
    assert FULL.scene == "apartment" and FULL.n_eval_episodes == 100 and FULL.max_episode_steps == 500
    learned = [m.timesteps for m in FULL.methods.values() if m.kind not in ("oracle", "random")]
    assert len(learned) == 9 and all(t > 0 for t in learned)
    assert [k for k, m in FULL.methods.items() if m.perception] == ["hiem-perception"]
    assert all(m.timesteps <= 2_000 for m in QUICK.methods.values())


def test_quick_every_row_trains_evaluates_and_lands_in_the_table(quick_run: tuple[Path, dict]) -> None:
    out, summary = quick_run
    table = (out / "table.md").read_text()
    results = json.loads((out / "results.json").read_text())
    assert set(results["results"]) == set(QUICK.methods)
    for key, spec in QUICK.methods.items():
        assert f"| {spec.label} |" in table
        row = results["results"][key]
        assert row["metrics"]["n_episodes"] == QUICK.n_eval_episodes
        assert 0.0 <= row["metrics"]["spl"] <= row["metrics"]["success_rate"] <= 1.0
        if spec.timesteps:  # trained: checkpoint and learning curve
            assert (out / "methods" / key / "model.zip").exists()
            assert row["curve"] and row["curve"][-1]["timesteps"] <= spec.timesteps
            assert row["train_wall_s"] > 0
        assert row["perception"] == ("predicted" if spec.perception else "ground truth")
    oracle = results["results"]["oracle"]["metrics"]
    assert oracle["success_rate"] == 1.0 and oracle["spl"] == 1.0
    assert len(json.loads((out / "episodes.json").read_text())["episodes"]) == QUICK.n_eval_episodes
    for key in FIGURE_METHODS:  # Fig. 3: same start for all; HIEM-family with sub-goals per pose
        traj = results["results"][key]["trajectory"]
        assert traj["poses"][0] == results["results"]["dqn"]["trajectory"]["poses"][0]
        if key != "dqn":
            assert len(traj["subgoals"]) == len(traj["poses"])
    check_png(out / "learning_curves.png")
    check_png(out / "trajectories.png")
    assert summary["settings"]["scene"] == QUICK.scene


def test_resume_skips_finished_methods(quick_run: tuple[Path, dict], capsys: pytest.CaptureFixture[str]) -> None:
    out, _ = quick_run
    done = out / "methods" / "dqn" / "result.json"
    before = done.stat().st_mtime_ns
    redo = out / "methods" / "random"
    for f in redo.iterdir():
        f.unlink()
    redo.rmdir()
    summary = reproduce.run(["--quick", "--out", str(out), "--methods", "dqn,random"])
    printed = capsys.readouterr().out
    assert "DQN: result exists" in printed and "Random: evaluating" in printed
    assert done.stat().st_mtime_ns == before
    assert (redo / "result.json").exists()
    assert set(summary["results"]) == set(QUICK.methods)  # the table still covers every saved row


def test_parallel_jobs_and_runs_of_different_methods_add_up(tmp_path: Path) -> None:
    reproduce.run(["--quick", "--out", str(tmp_path), "--jobs", "2", "--methods", "oracle,random"])
    summary = reproduce.run(["--quick", "--out", str(tmp_path), "--methods", "dqn"])
    assert list(summary["results"]) == ["oracle", "random", "dqn"]  # the paper's order
    table = (tmp_path / "table.md").read_text()
    assert all(f"| {name} |" in table for name in ("Oracle", "Random", "DQN"))
    assert summary["results"]["oracle"]["metrics"]["spl"] == 1.0


def test_unknown_method_is_refused(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="unknown methods"):
        reproduce.run(["--quick", "--out", str(tmp_path), "--methods", "dqn,ppo"])


def test_other_settings_are_refused(quick_run: tuple[Path, dict]) -> None:
    out, _ = quick_run
    with pytest.raises(SystemExit, match="other settings"):
        reproduce.run(["--quick", "--out", str(out), "--seed", "7", "--methods", "random"])


def test_settings_conflicts_only_count_saved_rows(tmp_path: Path) -> None:
    base = {"seed": 0, "methods": {"dqn": {"timesteps": 10}, "hiem": {"timesteps": 10}}}
    assert reproduce.settings_conflicts(base, base, tmp_path) == []
    assert reproduce.settings_conflicts(base, {**base, "seed": 1}, tmp_path) == ["seed"]
    added = {**base, "methods": {**base["methods"], "hiem-dc": {"timesteps": 10}}}
    assert reproduce.settings_conflicts(base, added, tmp_path) == []  # a new row joins the table
    changed = {**base, "methods": {**base["methods"], "hiem": {"timesteps": 20}}}
    assert reproduce.settings_conflicts(base, changed, tmp_path) == []  # not trained yet: nothing to mix
    (tmp_path / "methods" / "hiem").mkdir(parents=True)
    (tmp_path / "methods" / "hiem" / "result.json").write_text("{}")
    assert reproduce.settings_conflicts(base, changed, tmp_path) == ["methods.hiem"]


def test_a_setting_added_since_a_folder_was_written_counts_as_its_default(tmp_path: Path) -> None:
    # folders written before Settings.resolution existed were 32 px runs: they still resume
    current = {"seed": 0, "resolution": 32, "methods": {}}
    older = {"seed": 0, "methods": {}}
    assert reproduce.settings_conflicts(older, current, tmp_path) == []
    assert reproduce.settings_conflicts(older, {**current, "resolution": 40}, tmp_path) == ["resolution"]
    assert FULL.resolution == QUICK.resolution == 32  # the packaged perception model's
