"""How HIEM's options end (issue 22): :class:`~hiem_sb3.hiem.acting.OptionCounts` on hand-made
situations, its summary, the training and evaluation records kept apart, and the learning curve's
points carrying them."""

from __future__ import annotations

import importlib.util
import json
from collections import Counter
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from hiem_sb3.common.buffers import HIEMFrame
from hiem_sb3.common.evaluation import save_episodes
from hiem_sb3.hiem.acting import END_REASONS, OPTION_KINDS, OptionCounts, _head_ends_merged, option_summary
from tests.test_hiem import N_LABELS, SOFA, TV, FakeObjectSearchEnv, small_model

BENCHMARK = Path(__file__).resolve().parent.parent / "benchmarks" / "oracle_decomposition.py"
R = {name: i for i, name in enumerate(END_REASONS)}
K = {name: i for i, name in enumerate(OPTION_KINDS)}


def forced_situation(
    model: object, head_bias: float, alpha: float = 0.0, favoured: int | None = None
) -> tuple[OptionCounts, object]:
    """Six envs, each option ending (or not) one way, after one step of the hierarchy:

    0 the sofa reached; 1 the sofa in none of the history's frames (lost); 2 the sofa in view at its
    25th step (cap); 3 "random" seeing the TV appear (new sight); 4 the sofa in view, 3 steps (only the
    termination head can end it); 5 its episode just ended (a new one starts). ``favoured``: a
    sub-goal index that Q_h puts first everywhere, chosen greedily (None: Q_h as initialised, at
    epsilon 0.1).
    """
    n, hierarchy = 6, model._hierarchy()  # type: ignore[attr-defined]
    sofa, random = model.subgoal_label_ids.index(SOFA), model.random_subgoal  # type: ignore[attr-defined]
    state = model.initial_state(n)  # type: ignore[attr-defined]
    state.subgoal[:] = [sofa, sofa, sofa, random, sofa, sofa]
    state.option_steps[:] = [3, 4, 25, 2, 3, 7]
    state.visible[:, :, SOFA] = True
    state.visible[1, :, SOFA] = False
    shares = np.zeros((n, N_LABELS), dtype=np.float32)
    shares[:, SOFA] = [0.5, 0.0, 0.05, 0.0, 0.05, 0.05]  # the threshold is the env's 0.2
    shares[3, TV] = 0.01  # in none of the earlier frames
    r = state.seg.shape[2]
    frame = HIEMFrame(
        np.zeros((n, r, r, N_LABELS), np.uint8), np.zeros((n, r, r), np.uint8), np.full(n, SOFA, np.int64)
    )
    counts = OptionCounts(n)
    counts.extrinsic[:] = [3, 1, 0, 0, 3, 7]  # Q_l^e's steps: all, some, none, ("random"), all, all
    high = model.policy.high  # type: ignore[attr-defined]
    with th.no_grad():
        high.term_head.bias.fill_(head_bias)
        if favoured is not None:
            high.q_head.weight.zero_()
            high.q_head.bias.zero_()
            high.q_head.bias[favoured] = 10.0
    starts = np.array([False] * 5 + [True])
    high_epsilon = 0.1 if favoured is None else 0.0
    _, after, _ = hierarchy.step(
        frame, shares, state, starts, False, 0.1, alpha, counts=counts, high_epsilon=high_epsilon
    )
    return counts, after


def test_each_end_reason_low_level_and_length_is_counted_where_it_happened() -> None:
    model = small_model()
    counts, after = forced_situation(model, head_bias=50.0)
    expected = {
        (R["reached"], K["extrinsic"], 3),
        (R["lost"], K["mixed"], 4),
        (R["cap"], K["proxy"], 25),
        (R["new_sight"], K["random"], 2),
        (R["head"], K["extrinsic"], 3),  # the head fired everywhere, but names only the end nothing else forced
        (R["episode"], K["extrinsic"], 7),
    }
    assert {tuple(int(i) for i in idx) for idx in np.argwhere(counts.ends)} == expected
    assert counts.ends.sum() == 6
    assert (after.option_steps == 1).all()  # every env chose anew and acted once
    np.testing.assert_array_equal(counts.extrinsic, np.ones(6))  # at alpha 0 that step was Q_l^e's

    summary = option_summary(counts.ends)
    assert summary["n_options"] == 6 and summary["length_mean"] == pytest.approx(44 / 6)
    assert summary["length_median"] == np.median([3, 4, 25, 2, 3, 7]) == 3.5
    assert summary["length1_share"] == 0.0 and summary["head_length1_share"] == 0.0
    assert summary["ends"] == {name: pytest.approx(1 / 6) for name in END_REASONS}
    assert summary["kinds"] == {"extrinsic": 0.5, "proxy": 1 / 6, "mixed": 1 / 6, "random": 1 / 6}
    assert summary["success_rate"] == pytest.approx(1 / 6) and summary["object_success_rate"] == pytest.approx(1 / 5)
    assert summary["extrinsic_success_rate"] == pytest.approx(1 / 3) and summary["proxy_success_rate"] == 0.0
    assert summary["extrinsic_ends"]["head"] == pytest.approx(1 / 3) and summary["extrinsic_ends"]["cap"] == 0.0


@pytest.mark.parametrize("again", [True, False], ids=["same sub-goal", "another"])
def test_a_head_end_records_whether_the_high_level_chose_the_same_sub_goal_again(again: bool) -> None:
    model = small_model()
    sofa = model.subgoal_label_ids.index(SOFA)
    counts, after = forced_situation(model, head_bias=50.0, favoured=sofa if again else model.random_subgoal)
    assert after.subgoal[4] == (sofa if again else model.random_subgoal)
    summary = option_summary(counts.ends)
    assert summary["ends"]["head"] == pytest.approx(1 / 6)  # a head end either way
    assert summary["head_same_share"] == (1.0 if again else 0.0)
    assert summary["extrinsic_ends"]["head"] == pytest.approx(1 / 3)
    # a checkpoint's counts from before the same-sub-goal row load, as head ends of another sub-goal
    old = OptionCounts()
    old.set_state({"ends": _head_ends_merged(counts.ends), "extrinsic": counts.extrinsic})
    assert option_summary(old.ends)["ends"] == summary["ends"] and option_summary(old.ends)["head_same_share"] == 0.0


@pytest.mark.parametrize("best", [True, False], ids=["running sub-goal best", "another better"])
@pytest.mark.parametrize("head_bias", [50.0, -50.0], ids=["head fires", "head silent"])
def test_the_head_decisions_are_counted_apart_where_the_running_sub_goal_is_best_and_not(
    best: bool, head_bias: float
) -> None:
    model = small_model()
    sofa = model.subgoal_label_ids.index(SOFA)
    counts, _ = forced_situation(model, head_bias=head_bias, favoured=sofa if best else model.random_subgoal)
    # env 4 alone: the others' options ended on their own (or their episode did), unasked
    beta = 1.0 if head_bias > 0 else 0.0
    decisions = option_summary(counts.ends, counts.head)["head_decisions"]
    assert decisions["states"] == 1 and decisions["keep_share"] == (1.0 if best else 0.0)
    assert decisions["beta_keep" if best else "beta_switch"] == pytest.approx(beta, abs=1e-6)
    assert decisions["beta_switch" if best else "beta_keep"] is None
    # a window: the difference of two snapshots counts what happened between them
    ends, head = counts.snapshot()
    assert option_summary(counts.ends - ends, counts.head - head)["head_decisions"]["states"] == 0
    assert counts.summary(since=(ends, head))["head_decisions"]["states"] == 0
    assert counts.summary()["head_decisions"] == decisions
    copy = OptionCounts()
    copy.set_state(counts.state())
    np.testing.assert_array_equal(copy.head, counts.head)


def test_a_silent_head_leaves_its_option_running_and_the_proxy_steps_are_not_extrinsic() -> None:
    model = small_model()
    counts, after = forced_situation(model, head_bias=-50.0, alpha=1.0)
    assert counts.ends[R["head"]].sum() == 0 and counts.ends.sum() == 5
    assert after.option_steps[4] == 4  # still the sofa option, one step longer
    np.testing.assert_array_equal(counts.extrinsic, [0, 0, 0, 0, 3, 0])  # the proxy acted: no Q_l^e step added


def test_inactive_envs_are_not_counted_and_a_summary_of_nothing_is_empty() -> None:
    model = small_model()
    counts = OptionCounts(6)
    counts.active = np.array([True, False, True, False, True, False])
    state = model.initial_state(6)
    state.subgoal[:], state.option_steps[:] = 0, [1, 1, 2, 2, 1, 1]
    counts.end_episodes(state, np.ones(6, dtype=bool), model.random_subgoal)
    assert counts.ends[R["episode"]].sum() == 3
    assert option_summary(counts.ends)["length1_share"] == pytest.approx(2 / 3)
    assert option_summary(np.zeros_like(counts.ends)) == {"n_options": 0}
    copy = OptionCounts()
    copy.set_state(counts.state())
    np.testing.assert_array_equal(copy.ends, counts.ends)


def test_training_counts_every_option_the_rollout_log_does_and_predict_counts_apart() -> None:
    env = make_vec_env(FakeObjectSearchEnv, n_envs=3, seed=1)
    model = small_model(env, learning_starts=20)
    model.learn(450)
    logged = Counter(model._option_lengths)  # the rollout log counts an episode's last option at once
    counted = model._options.ends.sum(axis=(0, 1))
    assert len(logged) and sum(logged.values()) < 1000  # the log's window holds them all
    # the counts see an episode's last option at the episode's next step: those of the last step wait
    missing = {k: logged[k] - int(counted[k]) for k in range(len(counted))}
    assert all(v >= 0 for v in missing.values())
    assert sum(missing.values()) == int(model._episode_starts.sum())
    assert model._options.ends[R["episode"]].sum() > 0  # episodes did end while options ran
    # the head decides at the steps where an option runs on unforced: at most one per env step, and
    # at least once per option it ended
    decided = model._options.head[:, 0].sum()
    assert model._options.ends[R["head"]].sum() <= decided <= 450
    training, training_head = model._options.ends.copy(), model._options.head.copy()
    obs, state = env.reset(), None
    for _ in range(60):
        actions, state = model.predict(obs, state)
        obs, *_ = env.step(actions)
    np.testing.assert_array_equal(model._options.ends, training)
    np.testing.assert_array_equal(model._options.head, training_head)
    assert model._eval_options.ends.sum() > 0 and model._eval_options.head[:, 0].sum() > 0


def test_curve_points_and_the_result_carry_the_option_statistics(tmp_path: Path) -> None:
    pytest.importorskip("hiem_envs")
    from hiem_sb3 import reproduce
    from hiem_sb3.common.evaluation import make_episodes
    from hiem_sb3.reproduce import QUICK
    from hiem_sb3.reproduce.settings import _clean, _rows

    settings = replace(QUICK, eval_freq=0, eval_freq_episodes=2, methods=_rows(900))  # the proxy: 300 frames
    env = reproduce.make_env(settings, "hiem")
    episodes = make_episodes(env, 3, settings.episodes_seed)
    env.close()
    result = reproduce.run_method("proxy", settings, tmp_path, episodes)
    lines = (tmp_path / "methods" / "proxy" / "seed0" / "curve.jsonl").read_text().splitlines()
    points = [json.loads(line) for line in lines]
    assert points == result["curve"] and len(points) >= 2
    for point in points:
        evaluation, training = point["options"]["eval"], point["options"]["train"]
        # the 3 curve episodes' options, and theirs only: each episode's end cuts its last option
        assert evaluation["n_options"] >= 3 and round(evaluation["ends"]["episode"] * evaluation["n_options"]) == 3
        assert evaluation["kinds"]["proxy"] + evaluation["kinds"]["random"] == pytest.approx(1.0)  # h-DQN: alpha 1
        assert training["n_options"] > 0 and sum(training["ends"].values()) == pytest.approx(1.0)
        assert training["head_decisions"]["states"] == 0  # no termination head in the proxy stage
    # the windows add up to the whole training's counts up to the last point
    total = result["hierarchy"]["options"]["n_options"]
    assert result["hierarchy"]["options"]["head_decisions"]["states"] == 0  # the whole training's, head included
    assert sum(p["options"]["train"]["n_options"] for p in points) <= total
    assert result["protocols"]["authors"]["options"]["n_options"] > 0

    # the oracle decomposition of the stage's trained parts, from the run folder
    (tmp_path / "settings.json").write_text(json.dumps(_clean(asdict(settings))))
    save_episodes(tmp_path / "episodes.json", episodes)
    spec = importlib.util.spec_from_file_location("oracle_decomposition", BENCHMARK)
    assert spec is not None and spec.loader is not None
    benchmark = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(benchmark)
    out = tmp_path / "decomposition.json"
    assert benchmark.main(["--run-folder", str(tmp_path), "--methods", "proxy,hiem", "--json", str(out)]) == 0
    rows = {row["row"]: row for row in json.loads(out.read_text())["rows"]}
    prefix = "proxy (300 frames): "  # no HIEM run in the folder: skipped
    assert list(rows) == [prefix + r for r in ("oracle high / oracle low", "oracle high / proxy low",
                                               "learned high / oracle low", "the model itself")]  # fmt: skip
    itself = rows[prefix + "the model itself"]  # with how its options ended, as the curve's points have it
    assert itself["option_length"] >= 1 and 0 <= itself["length1_share"] <= 1 and itself["head_share"] == 0
    assert all(0 <= row["object_reached"] <= 1 for row in rows.values())


def test_a_checkpoint_from_before_the_same_sub_goal_row_resumes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("hiem_envs")
    import pickle

    from hiem_sb3 import reproduce
    from hiem_sb3.common.checkpoints import ResumableCheckpointCallback, latest_checkpoint
    from hiem_sb3.common.evaluation import make_episodes
    from hiem_sb3.reproduce import QUICK
    from hiem_sb3.reproduce.settings import _rows

    settings = replace(QUICK, eval_freq=0, eval_freq_episodes=2, checkpoint_freq=100, methods=_rows(3600))
    env = reproduce.make_env(settings, "hiem")
    episodes = make_episodes(env, 3, settings.episodes_seed)
    env.close()

    def on_step(self: ResumableCheckpointCallback) -> bool:  # Ctrl-C past a checkpoint that follows a curve point
        if self.num_timesteps >= 320:
            raise KeyboardInterrupt
        return True

    with monkeypatch.context() as m:
        m.setattr(ResumableCheckpointCallback, "_on_step", on_step)
        with pytest.raises(KeyboardInterrupt):
            reproduce.run_method("proxy", settings, tmp_path, episodes)
    checkpoint = latest_checkpoint(tmp_path / "methods" / "proxy" / "seed0")
    assert checkpoint is not None
    with open(checkpoint / "state.pkl", "rb") as f:
        state = pickle.load(f)
    options = state["extra"]["options"]
    assert options["at_last_point"] is not None and len(state["extra"]["curve"]) >= 1
    # the layout before: one row per end reason, and no head decisions
    options["counts"]["ends"] = _head_ends_merged(options["counts"]["ends"])
    options["at_last_point"] = _head_ends_merged(options["at_last_point"])
    del options["counts"]["head"], options["head_at_last_point"]
    with open(checkpoint / "state.pkl", "wb") as f:
        pickle.dump(state, f)

    result = reproduce.run_method("proxy", settings, tmp_path, episodes, resume=True)
    later = [p for p in result["curve"] if p["timesteps"] > state["num_timesteps"]]
    assert later and all(p["options"]["train"]["n_options"] > 0 for p in later)
    assert result["hierarchy"]["options"]["n_options"] >= sum(p["options"]["train"]["n_options"] for p in later)


def test_the_decomposition_silences_the_head_for_its_extra_row_and_restores_it() -> None:
    spec = importlib.util.spec_from_file_location("oracle_decomposition", BENCHMARK)
    assert spec is not None and spec.loader is not None
    benchmark = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(benchmark)
    env = make_vec_env(FakeObjectSearchEnv, n_envs=3, seed=1)
    model = small_model(env, learning_starts=20)
    with th.no_grad():
        model.policy.high.term_head.bias.fill_(50.0)  # a head that ends every option it may

    def play() -> dict:
        ends, head = model._eval_options.snapshot()
        obs, state = env.reset(), None
        for _ in range(40):
            actions, state = model.predict(obs, state)
            obs, *_ = env.step(actions)
        return option_summary(model._eval_options.ends - ends, model._eval_options.head - head)

    with benchmark.head_silenced(model):
        silenced = play()
    assert silenced["n_options"] > 0 and silenced["ends"]["head"] == 0.0
    assert silenced["head_decisions"]["states"] == 0
    assert model.use_termination
    assert play()["ends"]["head"] > 0.5
    with pytest.raises(RuntimeError), benchmark.head_silenced(model):
        raise RuntimeError("an evaluation failed")
    assert model.use_termination
