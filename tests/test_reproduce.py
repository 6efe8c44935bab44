"""The Table I reproduction (``hiem-reproduce``): budgets, the staged pipeline end to end in its
``--quick`` mode, seeds, resuming, and the batched evaluation and frame stack it trains on."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import pytest
import torch as th

from hiem_sb3 import reproduce
from hiem_sb3.reproduce import FIGURE_METHODS, FULL, HDQN_PARTS, LAPTOP, PAPER, QUICK
from hiem_sb3.reproduce.settings import _clean, _rows

pytest.importorskip("hiem_envs")

LEARNED = ["a2c", "dqn", "oc", "proxy", "h-dqn", "hiem-proxy", "hiem-low", "hiem-term", "hiem", "hiem-perception"]
HIEM_FAMILY = ["hiem-proxy", "hiem-low", "hiem-term", "hiem", "hiem-perception"]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("reproduce")
    return out, reproduce.run(["--quick", "--out", str(out)])


def check_png(path: Path) -> None:
    assert path.exists(), path
    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 200
    assert float(img.std()) > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 5  # not a blank picture


def load(path: Path) -> object:
    from hiem_sb3 import HIEM

    return HIEM.load(path, device="cpu")


def test_budgets_and_stages() -> None:
    assert FULL is LAPTOP and QUICK.budget == "quick" and PAPER.budget == "paper"
    assert list(LAPTOP.methods) == [
        "oracle", "random", "a2c", "dqn", "oc", "proxy", "h-dqn", "hiem-proxy", "hiem-low", "hiem-term", "hiem",
        "hiem-perception",
    ]  # fmt: skip
    assert LAPTOP.scene == "apartment" and LAPTOP.n_eval_episodes == 100 and LAPTOP.max_episode_steps == 500
    assert LAPTOP.seeds == PAPER.seeds == (0, 1, 2) and QUICK.seeds == (0,)
    assert LAPTOP.eval_epsilon == 0.1 and LAPTOP.replay_ratio == 0.64
    for settings in (QUICK, LAPTOP, PAPER):
        m = settings.methods
        assert [k for k, s in m.items() if s.timesteps] == LEARNED
        assert not m["proxy"].row and all(s.row for k, s in m.items() if k != "proxy")
        assert m["proxy"].kwargs == {"variant": "h-dqn", "high_exploration_rate": 1.0} and m["proxy"].init_from is None
        assert (m["h-dqn"].init_from, m["h-dqn"].init_parts, m["h-dqn"].freeze) == ("proxy", ("proxy",), ())
        for key in HIEM_FAMILY:
            assert (m[key].init_from, m[key].init_parts, m[key].freeze) == ("h-dqn", HDQN_PARTS, ("proxy",))
        assert [k for k, s in m.items() if s.perception] == ["hiem-perception"]
    assert "high.term_head" not in HDQN_PARTS and "low" not in HDQN_PARTS
    # laptop: frames; the stages in the authors' proportions 1 : 2 : 3, every other learned row as HIEM
    lap = LAPTOP.methods
    assert all(s.episodes == 0 for s in lap.values())
    assert 3 * lap["proxy"].timesteps == lap["hiem"].timesteps
    assert 3 * lap["h-dqn"].timesteps == 2 * lap["hiem"].timesteps
    assert {lap[k].timesteps for k in LEARNED if k not in ("proxy", "h-dqn")} == {lap["hiem"].timesteps}
    # paper: the authors' episode counts, frames only a cap
    pap = PAPER.methods
    assert (pap["proxy"].episodes, pap["h-dqn"].episodes, pap["hiem"].episodes) == (100_000, 200_000, 300_000)
    assert {pap[k].episodes for k in LEARNED if k not in ("proxy", "h-dqn")} == {300_000}
    assert all(pap[k].timesteps >= 500 * pap[k].episodes for k in LEARNED)
    assert all(m.timesteps <= 2_000 for m in QUICK.methods.values())


def test_quick_runs_the_staged_pipeline_and_every_row_lands_in_the_table(quick_run: tuple[Path, dict]) -> None:
    out, summary = quick_run
    table = (out / "table.md").read_text()
    results = json.loads((out / "results.json").read_text())["results"]
    assert set(results) == set(QUICK.methods)
    for key, spec in QUICK.methods.items():
        assert (f"| {spec.label} | 1 |" in table) == spec.row  # Table I: rows only, with their seed count
        assert f"| {spec.label} |" in table  # the second table lists the stages too
        row = results[key]
        assert row["seeds"] == [0] and set(row["per_seed"]) == {"0"}
        per_seed = json.loads((out / "methods" / key / "seed0" / "result.json").read_text())
        assert per_seed["seed"] == 0 and per_seed["metrics"]["spl"] == row["metrics"]["spl"]
        assert row["metrics"]["success_rate_std"] is None  # one seed: no spread
        assert set(row["protocols"]) == {"authors", "greedy", "epsilon_0.05"}
        for name, metrics in row["protocols"].items():
            own = per_seed["protocols"][name]  # one seed: the table's figures are its own
            assert (metrics["success_rate"], metrics["spl"]) == (own["success_rate"], own["spl"]), name
            successes = own["success_rate"] * own["n_episodes"]  # a count of whole episodes
            assert successes == pytest.approx(round(successes)) and own["spl"] <= own["success_rate"], name
        assert per_seed["metrics"]["n_episodes"] == QUICK.n_eval_episodes
        if spec.timesteps:  # trained: checkpoint and learning curve against frames and wall time
            assert (out / "methods" / key / "seed0" / "model.zip").exists()
            # SB3 collects whole rollouts (train_freq steps of every env), so a run can pass its budget by one
            assert per_seed["timesteps"] >= spec.timesteps and row["curve"]
            assert row["curve"][-1]["timesteps"] <= per_seed["timesteps"]
            curve = row["curve"]  # frames, episodes and wall time grow from point to point
            assert curve[0]["wall_s"] > 0 and curve[-1]["episodes"] <= per_seed["train_episodes"]
            for field in ("timesteps", "episodes", "wall_s"):
                values = [point[field] for point in curve]
                assert values == sorted(values), (key, field)
            assert per_seed["train_wall_s"] > 0 and per_seed["train_episodes"] > 0
        assert row["perception"] == ("predicted" if spec.perception else "ground truth")
    for key in ["proxy", "h-dqn", *HIEM_FAMILY]:  # HIEM's option statistics, per stage
        assert results[key]["hierarchy"]["option_length_mean"] >= 1.0
    oracle = results["oracle"]["metrics"]
    assert oracle["success_rate"] == 1.0 and oracle["spl"] == 1.0
    assert len(json.loads((out / "episodes.json").read_text())["episodes"]) == QUICK.n_eval_episodes
    for key in FIGURE_METHODS:  # Fig. 3: same start for all; HIEM-family with sub-goals per pose
        traj = results[key]["trajectory"]
        assert traj["poses"][0] == results["dqn"]["trajectory"]["poses"][0]
        if key != "dqn":
            assert len(traj["subgoals"]) == len(traj["poses"])
    check_png(out / "learning_curves.png")
    check_png(out / "trajectories.png")
    assert summary["settings"]["scene"] == QUICK.scene and summary["protocols"]["authors"]["epsilon"] == 0.1


def test_stages_share_checkpoints(quick_run: tuple[Path, dict]) -> None:
    out, _ = quick_run
    seed0 = out / "methods"
    proxy, hdqn = load(seed0 / "proxy" / "seed0" / "model.zip"), load(seed0 / "h-dqn" / "seed0" / "model.zip")
    hdqn_run = json.loads((seed0 / "h-dqn" / "seed0" / "result.json").read_text())
    # h-DQN started from the proxy stage's saved proxy, and trained it on
    started = hdqn_run["init"]["start"]["proxy"]
    assert started == hdqn_run["init"]["source"]["proxy"] == reproduce.part_fingerprint(proxy, "proxy")
    assert reproduce.part_fingerprint(hdqn, "proxy") != started
    assert hdqn.frozen_parts == ()  # type: ignore[attr-defined]
    for key in HIEM_FAMILY:
        run = json.loads((seed0 / key / "seed0" / "result.json").read_text())
        assert run["init"]["from"] == "h-dqn" and run["init"]["frozen"] == ["proxy"]
        for part in HDQN_PARTS:  # every copied part started as the saved h-DQN's
            assert run["init"]["start"][part] == run["init"]["source"][part] == reproduce.part_fingerprint(hdqn, part)
        model = load(seed0 / key / "seed0" / "model.zip")
        assert tuple(model.frozen_parts) == ("proxy",)  # type: ignore[attr-defined]
        # the frozen proxy is still the h-DQN's after training
        for name, tensor in hdqn.policy.proxy.state_dict().items():  # type: ignore[attr-defined]
            assert th.equal(tensor, model.policy.proxy.state_dict()[name]), (key, name)  # type: ignore[attr-defined]


def test_a_second_seed_adds_up_to_mean_and_std(quick_run: tuple[Path, dict]) -> None:
    out, _ = quick_run
    summary = reproduce.run(["--quick", "--out", str(out), "--methods", "dqn", "--seeds", "0,1"])
    dqn = summary["results"]["dqn"]
    assert dqn["seeds"] == [0, 1] and set(dqn["per_seed"]) == {"0", "1"}
    assert (out / "methods" / "dqn" / "seed1" / "model.zip").exists()
    spl = [dqn["per_seed"][s]["metrics"]["spl"] for s in ("0", "1")]
    assert dqn["metrics"]["spl"] == pytest.approx(np.mean(spl))
    assert dqn["metrics"]["spl_std"] == pytest.approx(np.std(spl))
    assert "| DQN | 2 |" in (out / "table.md").read_text()
    assert summary["results"]["hiem"]["seeds"] == [0]  # rows of one seed stay as they were


def test_table_gives_mean_plus_minus_std() -> None:
    def run(seed: int, sr: float, spl: float) -> dict:
        metrics = {"success_rate": sr, "avg_steps": 10.0, "avg_min_steps": 5.0, "spl": spl}
        metrics["avg_discounted_return"] = 0.5
        return {
            "key": "hiem", "label": "HIEM", "kind": "hiem", "row": True, "perception": "ground truth", "seed": seed,
            "timesteps": 100, "train_episodes": 4, "train_wall_s": 1.0, "eval_wall_s": 1.0, "episodes": [],
            "protocols": {"authors": metrics, "greedy": metrics}, "curve": [], "hierarchy": {},
        }  # fmt: skip

    row = reproduce.summarize_row([run(0, 0.4, 0.2), run(1, 0.6, 0.4)])
    assert row["metrics"]["success_rate"] == pytest.approx(0.5)
    assert row["metrics"]["success_rate_std"] == pytest.approx(0.1)
    table = reproduce.make_table([row])
    assert "| HIEM | 2 | 0.50 ± 0.10 | 10.00 / 5.00 | 0.30 ± 0.10 | 0.50 ± 0.00 |" in table


def test_resume_skips_finished_runs(quick_run: tuple[Path, dict], capsys: pytest.CaptureFixture[str]) -> None:
    out, _ = quick_run
    done = out / "methods" / "dqn" / "seed0" / "result.json"
    before = done.stat().st_mtime_ns
    redo = out / "methods" / "random" / "seed0"
    for f in redo.iterdir():
        f.unlink()
    redo.rmdir()
    summary = reproduce.run(["--quick", "--out", str(out), "--methods", "dqn,random"])
    printed = capsys.readouterr().out
    assert "DQN, seed 0: result exists" in printed and "Random: evaluating" in printed
    assert done.stat().st_mtime_ns == before
    assert (redo / "result.json").exists()
    assert set(summary["results"]) == set(QUICK.methods)  # the table still covers every saved row


def test_an_interrupted_run_resumes_from_its_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from hiem_sb3.common.checkpoints import ResumableCheckpointCallback

    def on_step(self: ResumableCheckpointCallback) -> bool:  # Ctrl-C in HIEM's run, past a checkpoint
        if self.folder.parent.parent.name == "hiem" and self.num_timesteps >= 300:
            raise KeyboardInterrupt
        return True

    out = tmp_path / "cut"
    with monkeypatch.context() as m:
        m.setattr(ResumableCheckpointCallback, "_on_step", on_step)
        with pytest.raises(KeyboardInterrupt):
            reproduce.run(["--quick", "--out", str(out), "--methods", "hiem"])
    folder = out / "methods" / "hiem" / "seed0"
    assert not (folder / "result.json").exists() and (out / "methods" / "h-dqn" / "seed0" / "result.json").exists()
    saved = json.loads((folder / "checkpoints" / "latest.json").read_text())["num_timesteps"]
    assert 200 <= saved < 300
    capsys.readouterr()
    reproduce.run(["--quick", "--out", str(out), "--methods", "hiem", "--resume"])
    printed = capsys.readouterr().out
    assert f"HIEM, seed 0: resumed at {saved} frames" in printed and "h-DQN, seed 0: result exists" in printed
    # progress goes on from the checkpoint: its lines a period past it, its training time carried over
    lines = [
        (int(d), int(t))
        for d, t in re.findall(r"^  \[HIEM, seed 0\] (\d+)/\d+ frames, \d+ episodes, (\d+) s", printed, re.M)
    ]
    assert lines and all(done >= saved + QUICK.progress_freq for done, _ in lines)
    result = json.loads((folder / "result.json").read_text())
    assert result["timesteps"] >= QUICK.methods["hiem"].timesteps
    assert result["init"]["from"] == "h-dqn"  # the stage record survives the checkpoint
    frames = [point["timesteps"] for point in result["curve"]]
    assert frames == sorted(frames) and frames[0] <= saved < frames[-1]  # the curve before the cut is kept
    resumed = load(folder / "model.zip")
    assert "proxy" in resumed.frozen_parts  # type: ignore[attr-defined]
    assert resumed.learning_starts == QUICK.learning_starts  # type: ignore[attr-defined]  # the replay came back


def test_progress_lines_and_the_table_count_the_frames_trained(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # quick: 133 and 266 frames for the stages, trained in whole rollouts of 25 steps of 4 envs
    reproduce.run(["--quick", "--out", str(tmp_path), "--methods", "h-dqn"])
    printed = capsys.readouterr().out
    targets = {m[1]: int(m[2]) for m in re.finditer(r"^(.+), seed 0: training (\d+) frames", printed, re.M)}
    assert set(targets) == {"proxy (stage)", "h-DQN"}
    progress = re.findall(r"^  \[(.+), seed 0\] (\d+)/(\d+) frames", printed, re.M)
    assert {label for label, _, _ in progress} == set(targets)
    for label, done, total in progress:  # every line out of the target the run trains to
        assert int(total) == targets[label] and int(done) <= targets[label], (label, done, total)
    table = (tmp_path / "table.md").read_text()
    for key, label in (("proxy", "proxy (stage)"), ("h-dqn", "h-DQN")):
        result = json.loads((tmp_path / "methods" / key / "seed0" / "result.json").read_text())
        assert result["timesteps"] == targets[label] >= QUICK.methods[key].timesteps
        assert result["curve"][-1]["timesteps"] <= targets[label]
    assert "| h-DQN | 1 |" in table and f"| {targets['h-DQN']:,} |" in table  # the table's frames


def test_frames_scales_every_learned_row_and_the_stages() -> None:
    settings = reproduce.choose_settings(reproduce.parse_args(["--frames", "1350000"]))
    assert settings.budget == "laptop" and settings.eval_freq == 270_000
    spans = {k: m.timesteps for k, m in settings.methods.items()}
    assert spans["proxy"] == 450_000 and spans["h-dqn"] == 900_000
    assert all(spans[k] == 1_350_000 for k in ("a2c", "dqn", "oc", *HIEM_FAMILY))
    assert spans["oracle"] == spans["random"] == 0


def test_a_row_brings_its_stages_and_waits_for_them() -> None:
    assert reproduce.with_stages(["hiem"], LAPTOP) == ["proxy", "h-dqn", "hiem"]
    assert reproduce.with_stages(["dqn", "h-dqn"], LAPTOP) == ["dqn", "proxy", "h-dqn"]
    assert reproduce.run_seeds(LAPTOP, "random") == (0,) and reproduce.run_seeds(LAPTOP, "hiem") == (0, 1, 2)


def test_parallel_jobs_and_runs_of_different_methods_add_up(tmp_path: Path) -> None:
    reproduce.run(["--quick", "--out", str(tmp_path), "--jobs", "2", "--methods", "oracle,random"])
    summary = reproduce.run(["--quick", "--out", str(tmp_path), "--methods", "dqn"])
    assert list(summary["results"]) == ["oracle", "random", "dqn"]  # the paper's order
    table = (tmp_path / "table.md").read_text()
    assert all(f"| {name} |" in table for name in ("Oracle", "Random", "DQN"))
    assert summary["results"]["oracle"]["metrics"]["spl"] == 1.0


def test_batched_evaluation_matches_evaluate(quick_run: tuple[Path, dict]) -> None:
    from hiem_sb3 import HindsightDQN, evaluate, load_episodes

    out, _ = quick_run
    episodes = load_episodes(out / "episodes.json")
    for key, model in (  # the default recipe's DQN row is a HindsightDQN
        ("dqn", HindsightDQN.load(out / "methods" / "dqn" / "seed0" / "model.zip", device="cpu")),
        ("hiem", load(out / "methods" / "hiem" / "seed0" / "model.zip")),
    ):
        spec = QUICK.methods[key]
        single = reproduce.make_env(QUICK, spec.kind)
        venv = reproduce.make_vec(QUICK, spec, 4, seed=0)  # 6 episodes: two chunks, the second padded
        with reproduce.evaluation_alpha(model):  # alpha 0, as evaluate_batch evaluates
            one = evaluate(model, single, episodes=episodes, deterministic=True)  # type: ignore[arg-type]
        batch = reproduce.evaluate_batch(model, venv, episodes, True, None)
        assert batch["episodes"] == one["episodes"], key
        single.close()
        venv.close()


def test_a_finished_run_ships_as_a_pretrained_agent(
    quick_run: tuple[Path, dict], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import hiem_sb3.pretrained as pretrained
    from hiem_sb3 import evaluate, load_episodes
    from hiem_sb3.reproduce.shipping import ship_run, unseen_episodes

    out, _ = quick_run
    manifest = ship_run(out, "hiem", 0, "quick-hiem", n_unseen=4, unseen_seed=3, out_dir=tmp_path)
    result = json.loads((out / "methods" / "hiem" / "seed0" / "result.json").read_text())
    results = manifest["results"]
    for name, own in result["protocols"].items():  # the run's own figures on its fixed episodes
        assert (results[name]["success_rate"], results[name]["spl"]) == (own["success_rate"], own["spl"]), name
    assert f"{QUICK.n_eval_episodes} fixed" in results["episodes"] and results["unseen"]["n_episodes"] == 4
    longest = results["greedy"]["max_success_steps"]  # the greedy replay's longest success
    assert (longest > 0) == (results["greedy"]["success_rate"] > 0) and longest <= QUICK.max_episode_steps
    assert (
        manifest["algo"] == "HIEM"
        and "--budget quick" in manifest["training"]
        and "from the h-dqn stage" in (manifest["training"])
    )
    # the unseen figures are the shipped agent's, loaded as a user loads it, on episodes the run never judged
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path)
    env = gym.make("ObjectSearch-v0", **manifest["env_kwargs"], max_episode_steps=QUICK.max_episode_steps)
    fixed = load_episodes(out / "episodes.json")
    episodes = unseen_episodes(env, 4, 3, fixed)
    assert len(episodes) == 4 and not set(episodes) & set(fixed)
    model = pretrained.load_pretrained("quick-hiem", env=env, device="cpu")
    np.random.seed(3)
    model.set_random_seed(3)
    with reproduce.evaluation_alpha(model):
        again = evaluate(model, env, episodes=episodes, deterministic=False, exploration_rate=QUICK.eval_epsilon)
    assert (again["success_rate"], again["spl"]) == (results["unseen"]["success_rate"], results["unseen"]["spl"])
    env.close()
    # what cannot ship says what can
    with pytest.raises(ValueError, match=r"finished: .*hiem:0"):
        ship_run(out, "hiem", 5, "nope", out_dir=tmp_path)
    with pytest.raises(ValueError, match="shippable: the HIEM-class rows"):
        ship_run(out, "a2c", 0, "nope", out_dir=tmp_path)
    with pytest.raises(ValueError, match="not a hiem-reproduce folder"):
        ship_run(tmp_path, "hiem", 0, "nope", out_dir=tmp_path)
    # an agent that does not replay the run's greedy figures is not the run's: nothing is written
    copy = tmp_path / "copy"
    run = copy / "methods" / "hiem" / "seed0"
    run.mkdir(parents=True)
    for name in ("settings.json", "episodes.json"):
        shutil.copy(out / name, copy / name)
    shutil.copy(out / "methods" / "hiem" / "seed0" / "model.zip", run / "model.zip")
    result["protocols"]["greedy"]["success_rate"] += 0.5
    (run / "result.json").write_text(json.dumps(result))
    with pytest.raises(ValueError, match="not the run's agent"):
        ship_run(copy, "hiem", 0, "nope", n_unseen=1, out_dir=tmp_path)
    assert not (tmp_path / "nope.json").exists()


def test_the_replay_holds_buffer_size_transitions_in_all() -> None:
    for key in ("oc", "hiem"):  # HIEM's and OC's buffer_size counts all envs together, as DQN's does
        spec = QUICK.methods[key]
        venv = reproduce.make_vec(QUICK, spec, QUICK.n_envs, seed=0)
        model = reproduce.build_model(spec, QUICK, venv)
        assert model.replay_buffer.buffer_size * QUICK.n_envs == QUICK.buffer_size, key
        venv.close()


def test_the_paper_budget_carries_the_authors_settings() -> None:
    from hiem_sb3.common.optim import FlatRMSprop
    from hiem_sb3.common.replay_ratio import replay_ratio

    p = PAPER
    assert (p.buffer_size, p.dqn_buffer_size, p.batch_size, p.learning_rate) == (10_000, 10_000, 64, 1e-4)
    assert (p.replay_ratio, p.target_update_interval, p.max_episode_steps) == (0.64, 100_000, 500)
    assert (p.alpha_warmup_episodes, p.decay_episodes, p.eval_epsilon, p.n_eval_episodes) == (100, 10_000, 0.1, 100)
    # the curve: SR and SPL on the 100 fixed episodes every 10,000 episodes (not frames)
    assert (p.eval_freq, p.eval_freq_episodes, p.n_curve_episodes) == (0, 10_000, 100)
    # the studio builds faster; the rest is the paper's (the command line applies the recipe's rows so too)
    settings = reproduce.apply_recipe(replace(p, recipe="paper", scene="studio"))
    assert reproduce.apply_recipe(settings) == settings
    venv = reproduce.make_vec(settings, p.methods["hiem"], p.n_envs, seed=0)
    for key in ("proxy", "h-dqn", "hiem-proxy", "hiem-low", "hiem-term", "hiem"):
        m = reproduce.build_model(settings.methods[key], settings, venv)
        # the authors' h-DQN and HIEM-term code: beta' = 1 in every target, options end reached or capped;
        # their h-DQN keeps the pretrained proxy frozen, as every HIEM row does
        authors_no_head = key in ("h-dqn", "hiem-term")
        assert (m.fixed_termination, m.option_end) == ((1.0, "never") if authors_no_head else (0.0, "invalid")), key
        assert settings.methods[key].freeze == (() if key == "proxy" else ("proxy",)), key
        # the HIEM rows start with h-DQN's RMSProp state, as the authors' restore did
        assert settings.methods[key].init_optimizer == key.startswith("hiem"), key
        # and force beta' to 1 only where the sub-goal is gone, as the authors' HIEM code does
        heads = key in ("hiem", "hiem-low", "hiem-proxy")
        assert m.beta_forced == ("invalid" if heads else "ends"), key
        assert replay_ratio(m.batch_size, m.gradient_steps, m.train_freq.frequency, m.n_envs) == 0.64, key
        assert (m.buffer_size, m.batch_size, m.learning_rate, m.target_update_interval) == (10_000, 64, 1e-4, 100_000)
        assert (m.gamma, m.max_grad_norm, m.max_option_steps, m.tau) == (0.99, 40.0, 25, 1.0), key
        assert all(isinstance(o, FlatRMSprop) for o in m.policy.optimizers()), key
        # epsilon 1 -> 0.1 over 10,000 episodes for the extrinsic low level; high level and proxy at 0.1
        assert m.exploration_fraction is None and m._epsilon_at_episode(10_000) == pytest.approx(0.1), key
        assert m._epsilon_at_episode(0) == 1.0 and m.proxy_exploration_rate == 0.1, key
        assert m.high_exploration_rate == (1.0 if key == "proxy" else 0.1), key  # the stage picks at random
        if key in ("hiem", "hiem-term"):  # alpha 1 for 100 episodes, then to 0 over 10,000
            assert m.alpha_fraction is None and m._alpha_at_episode(100) == 1.0, key
            assert m._alpha_at_episode(5_100) == pytest.approx(0.5) and m._alpha_at_episode(10_100) == 0.0, key
    venv.close()


def test_the_curve_is_taken_every_so_many_episodes_and_written_as_it_grows(tmp_path: Path) -> None:
    from hiem_sb3.common.evaluation import make_episodes

    settings = replace(QUICK, eval_freq=0, eval_freq_episodes=2, methods=_rows(1200))  # the proxy: 400 frames
    env = reproduce.make_env(settings, "hiem")
    episodes = make_episodes(env, 3, settings.episodes_seed)
    env.close()
    result = reproduce.run_method("proxy", settings, tmp_path, episodes)
    curve = result["curve"]
    assert len(curve) >= 2 and [point["episodes"] // 2 for point in curve] == list(range(1, len(curve) + 1))
    assert all(point["wall_s"] > 0 for point in curve)
    lines = (tmp_path / "methods" / "proxy" / "seed0" / "curve.jsonl").read_text().splitlines()
    assert [json.loads(line) for line in lines] == curve


@pytest.mark.parametrize("pooled", [False, True])
def test_vec_history_stacks_as_wrap_history(pooled: bool) -> None:
    """Also with the vector env's pooled maps, which ``PooledObservation`` gives a single env, bit for bit."""
    from hiem_envs.pooling import PooledObservation
    from hiem_sb3 import make_vec_env, wrap_history

    kwargs = {"scene": "studio", "resolution": 32, "max_episode_steps": 7}
    vec_kwargs = {**kwargs, "pooled_resolution": 10} if pooled else kwargs
    venv = reproduce.VecHistory(make_vec_env("ObjectSearch-v0", n_envs=1, seed=3, env_kwargs=vec_kwargs))
    single = gym.make("ObjectSearch-v0", **kwargs)
    env = wrap_history(PooledObservation(single, 10) if pooled else single)
    assert venv.observation_space == env.observation_space
    assert ("pooled_segmentation" in env.observation_space.spaces) == pooled  # type: ignore[attr-defined]
    assert "label_shares" not in env.observation_space.spaces  # type: ignore[attr-defined]
    obs, _ = env.reset(seed=3)
    vobs = venv.reset()
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(20):  # crosses episode ends (7 steps each)
        assert all(np.array_equal(vobs[k][0], obs[k]) for k in obs)
        action = int(rng.integers(env.action_space.n))  # type: ignore[attr-defined]
        obs, _, terminated, truncated, _ = env.step(action)
        vobs, _, dones, infos = venv.step(np.array([action]))
        if terminated or truncated:
            ends += 1
            assert dones[0]
            last = infos[0]["terminal_observation"]
            assert all(np.array_equal(last[k], obs[k]) for k in obs)  # the ended episode's stack
            obs, _ = env.reset()
    assert ends >= 2
    venv.close()
    env.close()


def test_bad_command_lines_are_refused(tmp_path: Path, quick_run: tuple[Path, dict]) -> None:
    with pytest.raises(SystemExit, match="unknown methods"):
        reproduce.run(["--quick", "--out", str(tmp_path), "--methods", "dqn,ppo"])
    with pytest.raises(SystemExit, match="contradicts"):
        reproduce.run(["--quick", "--budget", "paper", "--out", str(tmp_path)])
    for seeds in ("", "a,b", "1,1", "-1"):
        with pytest.raises(SystemExit, match="--seeds"):
            reproduce.run(["--quick", "--seeds", seeds, "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="not both"):
        reproduce.run(["--quick", "--seeds", "0", "--seed", "1", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--frames must be at least 3"):
        reproduce.run(["--quick", "--frames", "0", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--budget paper counts episodes"):
        reproduce.run(["--budget", "paper", "--frames", "1000", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--resume .* or --overwrite .*, not both"):
        reproduce.run(["--quick", "--resume", "--overwrite", "--out", str(tmp_path)])
    out, _ = quick_run
    with pytest.raises(SystemExit, match="other settings"):
        reproduce.run(["--quick", "--out", str(out), "--episodes", "5", "--methods", "random"])
    with pytest.raises(SystemExit, match="other settings"):
        reproduce.run(["--budget", "laptop", "--out", str(out), "--methods", "random"])


def test_settings_conflicts_only_count_saved_rows(tmp_path: Path) -> None:
    base = {"seeds": [0], "n_envs": 4, "methods": {"dqn": {"timesteps": 10}, "hiem": {"timesteps": 10}}}
    assert reproduce.settings_conflicts(base, base, tmp_path) == []
    assert reproduce.settings_conflicts(base, {**base, "n_envs": 8}, tmp_path) == ["n_envs"]
    assert reproduce.settings_conflicts(base, {**base, "seeds": [1, 2]}, tmp_path) == []  # seeds add up
    added = {**base, "methods": {**base["methods"], "hiem-dc": {"timesteps": 10}}}
    assert reproduce.settings_conflicts(base, added, tmp_path) == []  # a new row joins the table
    changed = {**base, "methods": {**base["methods"], "hiem": {"timesteps": 20}}}
    assert reproduce.settings_conflicts(base, changed, tmp_path) == []  # not trained yet: nothing to mix
    (tmp_path / "methods" / "hiem" / "seed2").mkdir(parents=True)
    (tmp_path / "methods" / "hiem" / "seed2" / "result.json").write_text("{}")
    assert reproduce.settings_conflicts(base, changed, tmp_path) == ["methods.hiem"]


def test_a_setting_added_since_a_folder_was_written_counts_as_its_default(tmp_path: Path) -> None:
    # folders written before Settings.resolution existed were 32 px runs: they still resume
    current = {"seeds": [0], "resolution": 32, "methods": {}}
    older = {"seeds": [0], "methods": {}}
    assert reproduce.settings_conflicts(older, current, tmp_path) == []
    assert reproduce.settings_conflicts(older, {**current, "resolution": 40}, tmp_path) == ["resolution"]
    assert FULL.resolution == QUICK.resolution == 32  # the packaged perception model's


def test_quick_on_a_local_ray_cluster_of_two(tmp_path: Path) -> None:
    """``--backend ray``: every (row, seed) a Ray task, stages before their rows, one merged table."""
    pytest.importorskip("ray", reason="Ray is an optional extra (pip install 'hiem[ray]'); the tests extra has it")
    summary = reproduce.run(
        ["--quick", "--out", str(tmp_path), "--backend", "ray", "--jobs", "2", "--methods", "random,h-dqn"]
    )
    assert {"random", "h-dqn"} <= set(summary["results"])
    assert (tmp_path / "methods" / "h-dqn" / "seed0" / "result.json").exists()
    assert (tmp_path / "methods" / "proxy" / "seed0" / "model.zip").exists()
    assert "h-DQN" in (tmp_path / "table.md").read_text()


def test_unknown_backend_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        reproduce.parse_args(["--quick", "--backend", "spark"])
    assert "invalid choice: 'spark' (choose from 'local', 'ray')" in capsys.readouterr().err


def test_concurrent_learner_trains_the_hiem_class_runs_and_is_part_of_the_settings(tmp_path: Path) -> None:
    summary = reproduce.run(["--quick", "--out", str(tmp_path), "--methods", "hiem", "--concurrent-learner"])
    assert summary["results"]["hiem"]["timesteps"] >= QUICK.methods["hiem"].timesteps
    for key in ("proxy", "h-dqn", "hiem"):
        model = load(tmp_path / "methods" / key / "seed0" / "model.zip")
        assert model.concurrent_learner and model._n_updates > 0  # type: ignore[attr-defined]
    assert json.loads((tmp_path / "settings.json").read_text())["concurrent_learner"] is True
    # acting one update period behind changes the results: a serial run may not join the folder
    with pytest.raises(SystemExit, match="concurrent_learner"):
        reproduce.run(["--quick", "--out", str(tmp_path), "--methods", "hiem"])


def test_the_recipe_picks_the_dqn_rows_algorithm_and_is_part_of_the_settings(tmp_path: Path) -> None:
    from stable_baselines3 import DQN

    from hiem_sb3 import HindsightDQN
    from hiem_sb3.reproduce.building import build_model, make_vec

    spec = QUICK.methods["dqn"]
    for recipe, cls in (("paper", DQN), ("efficient", HindsightDQN)):
        settings = replace(QUICK, recipe=recipe)
        venv = make_vec(settings, spec, 2, 0)
        model = build_model(spec, settings, venv, 0)
        assert type(model) is cls
        venv.close()
        hiem_spec = QUICK.methods["hiem"]
        venv = make_vec(settings, hiem_spec, 2, 0)
        hiem = build_model(hiem_spec, settings, venv, 0)
        efficient = recipe == "efficient"
        assert (hiem.hindsight_fraction > 0, hiem.return_lower_bound) == (efficient, efficient)
        # the paper's recipe keeps the authors' sub-goal space (no door frames) and 25-step random options
        from hiem_envs.scenes.catalogue import LABEL_IDS

        assert (LABEL_IDS["door_frame"] in hiem.subgoal_label_ids) == efficient
        assert hiem.random_option_end == ("new_sight" if efficient else "steps")
        venv.close()
    # a folder of one recipe refuses a run of the other, naming the setting; folders from before
    # recipes existed were the paper's
    paper = _clean(asdict(replace(QUICK, recipe="paper")))
    efficient = _clean(asdict(QUICK))
    # only the paper's recipe changes rows (the authors' h-DQN code), and the command line applies it
    assert reproduce.apply_recipe(QUICK) == QUICK
    args = reproduce.parse_args(["--quick", "--recipe", "paper"])
    applied = reproduce.choose_settings(args)
    assert applied.methods["h-dqn"].kwargs["fixed_termination"] == 1.0
    # a paper-recipe folder whose h-DQN result came from the paper's term = 0 refuses to mix the two
    (tmp_path / "methods" / "h-dqn" / "seed0").mkdir(parents=True)
    (tmp_path / "methods" / "h-dqn" / "seed0" / "result.json").write_text("{}")
    assert reproduce.settings_conflicts(paper, _clean(asdict(applied)), tmp_path) == ["methods.h-dqn"]
    # a row field added since (at its default) is no change
    without = {
        **paper,
        "methods": {k: {f: v for f, v in m.items() if f != "init_optimizer"} for k, m in paper["methods"].items()},
    }
    assert reproduce.settings_conflicts(without, paper, tmp_path) == []
    assert reproduce.settings_conflicts(paper, efficient, tmp_path) == ["recipe"]
    older = {k: v for k, v in paper.items() if k != "recipe"}
    assert reproduce.settings_conflicts(older, paper, tmp_path) == []
    with pytest.raises(ValueError, match="valid"):
        reproduce.recipe_of(replace(QUICK, recipe="fast"))


def test_an_unknown_recipe_is_refused_naming_the_valid_ones(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        reproduce.parse_args(["--recipe", "fast"])
    assert "efficient" in capsys.readouterr().err
