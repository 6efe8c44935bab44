"""The bad-input catalogue of ``hiem-train`` (and the env arguments it passes on).

Every case is a clear error that names the argument, raised before anything is written (no
``--out`` folder is left behind), and the command works afterwards in the same process.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

import hiem_sb3
from hiem_sb3 import train

from .conftest import tiny_spec

SMALL = {"learning_starts": 20, "buffer_size": 200, "train_freq": 10, "policy_kwargs": "dict(net_arch=8)"}


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bad_input")
    tiny_spec().save(root / "tiny.json")
    entries = {
        "small": {"ObjectSearch-v0": SMALL},
        "other_env": {"CartPole-v1": SMALL},
        "unknown_key": {"ObjectSearch-v0": {**SMALL, "colour": "red"}},
        "unsafe": {"ObjectSearch-v0": {**SMALL, "policy_kwargs": "dict(net_arch=__import__('os').getpid())"}},
        "bad_schedule": {"ObjectSearch-v0": {**SMALL, "learning_rate": "lin_fast"}},
        "variant": {"ObjectSearch-v0": {**SMALL, "variant": "hiem-low"}},
        "frame_stack": {"ObjectSearch-v0": {**SMALL, "frame_stack": 2}},
        "normalize": {"ObjectSearch-v0": {**SMALL, "normalize": True}},
        "huge_buffer": {"ObjectSearch-v0": {**SMALL, "buffer_size": 10**12}},
        "a2c_key": {"ObjectSearch-v0": {**SMALL, "n_steps": 5}},
        "bad_value": {"ObjectSearch-v0": {**SMALL, "variant_typo": 1}},
    }
    paths = {name: root / f"{name}.yml" for name in entries}
    for name, data in entries.items():
        paths[name].write_text(yaml.safe_dump(data))
    (root / "broken.yml").write_text("ObjectSearch-v0: [unclosed\n")
    paths["broken"] = root / "broken.yml"
    paths["scene"] = root / "tiny.json"
    paths["root"] = root
    return paths


def base(files: dict[str, Path], out: Path, algo: str = "hiem", frames: str = "40") -> list[str]:
    return [
        "--algo",
        algo,
        "--env-kwargs",
        f"scene:{files['scene']}",
        "resolution:16",
        "max_episode_steps:20",
        "--frames",
        frames,
        "--hyperparams",
        str(files["small"]),
        "--out",
        str(out),
        "--eval-episodes",
        "1",
        "--no-progress",
    ]


def replace(argv: list[str], option: str, *values: str) -> list[str]:
    """``argv`` with ``option``'s values replaced (or the option added)."""
    if option in argv:
        i = argv.index(option)
        j = i + 1
        while j < len(argv) and not argv[j].startswith("--"):
            j += 1
        return [*argv[:i], option, *values, *argv[j:]]
    return [*argv, option, *values]


@pytest.fixture(scope="module")
def finished_run(files: dict[str, Path]) -> Path:
    out = files["root"] / "finished"
    train.run(base(files, out))
    return out


# (case id, how the command line changes, the argument named, a fragment of the message)
CASES = [
    ("unknown algo", lambda a, f: replace(a, "--algo", "ppo2"), "--algo", "invalid choice"),
    ("missing algo", lambda a, f: a[2:], "--algo", "is required"),
    ("unknown env", lambda a, f: replace(a, "--env", "Nope-v0"), "--env", "not a registered env"),
    ("env kwarg without colon", lambda a, f: replace(a, "--env-kwargs", "studio"), "--env-kwargs", "not key:value"),
    ("unknown env kwarg", lambda a, f: replace(a, "--env-kwargs", "colour:red"), "--env-kwargs", "colour"),
    ("unknown scene", lambda a, f: replace(a, "--env-kwargs", "scene:nowhere"), "--env-kwargs", "scene"),
    (
        "resolution too large",
        lambda a, f: replace(a, "--env-kwargs", f"scene:{f['scene']}", "resolution:100000"),
        "resolution",
        "largest resolution that fits",
    ),
    (
        "resolution too small",
        lambda a, f: replace(a, "--env-kwargs", f"scene:{f['scene']}", "resolution:4"),
        "resolution",
        "too small",
    ),
    ("zero envs", lambda a, f: [*a, "--n-envs", "0"], "--n-envs", ">= 1"),
    ("too many envs", lambda a, f: [*a, "--n-envs", "100000000"], "--n-envs", "that fits is"),
    (
        "too many separate envs",
        lambda a, f: [*a, "--n-envs", "100000000", "--vec-env", "dummy"],
        "--n-envs",
        "largest --n-envs that fits",
    ),
    ("frames not a number", lambda a, f: replace(a, "--frames", "lots"), "--frames", "number of frames"),
    ("zero frames", lambda a, f: replace(a, "--frames", "0"), "--frames", ">= 1"),
    ("fractional frames", lambda a, f: replace(a, "--frames", "10.5"), "--frames", "whole number"),
    ("missing YAML", lambda a, f: replace(a, "--hyperparams", "nope.yml"), "--hyperparams", "no such file"),
    ("broken YAML", lambda a, f: replace(a, "--hyperparams", str(f["broken"])), "--hyperparams", "not valid YAML"),
    (
        "YAML for another env",
        lambda a, f: replace(a, "--hyperparams", str(f["other_env"])),
        "--hyperparams",
        "no entry",
    ),
    ("unknown hyperparameter", lambda a, f: replace(a, "--hyperparams", str(f["unknown_key"])), "colour", "valid:"),
    ("other algo's key", lambda a, f: replace(a, "--hyperparams", str(f["a2c_key"])), "n_steps", "unknown"),
    (
        "unsafe policy_kwargs",
        lambda a, f: replace(a, "--hyperparams", str(f["unsafe"])),
        "policy_kwargs",
        "not allowed",
    ),
    ("bad schedule", lambda a, f: replace(a, "--hyperparams", str(f["bad_schedule"])), "learning_rate", "lin_"),
    ("variant in YAML", lambda a, f: replace(a, "--hyperparams", str(f["variant"])), "variant", "--algo"),
    ("frame_stack for HIEM", lambda a, f: replace(a, "--hyperparams", str(f["frame_stack"])), "frame_stack", "history"),
    ("rl-zoo normalize", lambda a, f: replace(a, "--hyperparams", str(f["normalize"])), "normalize", "not support"),
    (
        "buffer too large",
        lambda a, f: replace(a, "--hyperparams", str(f["huge_buffer"])),
        "buffer_size",
        "largest buffer_size that fits",
    ),
    (
        "DQN buffer too large",
        lambda a, f: replace(replace(a, "--algo", "dqn"), "--hyperparams", str(f["huge_buffer"])),
        "buffer_size",
        "largest buffer_size that fits",
    ),
    ("override without colon", lambda a, f: [*a, "--params", "buffer_size"], "--params", "not key:value"),
    ("override unknown key", lambda a, f: [*a, "--params", "colour:1"], "colour", "unknown hyperparameters"),
    ("negative seed", lambda a, f: [*a, "--seed", "-1"], "--seed", ">= 0"),
    ("seed not an int", lambda a, f: [*a, "--seed", "one"], "--seed", "invalid int"),
    ("negative eval freq", lambda a, f: [*a, "--eval-freq", "-1"], "--eval-freq", ">= 0"),
    ("zero eval episodes", lambda a, f: replace(a, "--eval-episodes", "0"), "--eval-episodes", ">= 1"),
    ("eval epsilon above 1", lambda a, f: [*a, "--eval-epsilon", "1.5"], "--eval-epsilon", "in [0.0, 1.0]"),
    ("negative save freq", lambda a, f: [*a, "--save-freq", "-5"], "--save-freq", ">= 0"),
    ("keep no checkpoint", lambda a, f: [*a, "--keep-checkpoints", "0"], "--keep-checkpoints", ">= 1"),
    ("negative threads", lambda a, f: [*a, "--num-threads", "-2"], "--num-threads", ">= 0"),
    ("unknown device", lambda a, f: [*a, "--device", "gpu9"], "--device", "not a torch device"),
    ("unknown vec env", lambda a, f: [*a, "--vec-env", "ray"], "--vec-env", "invalid choice"),
    ("resume without a run", lambda a, f: [*a, "--resume"], "--resume", "no checkpoint"),
]


@pytest.mark.parametrize(("case", "change", "argument", "fragment"), CASES, ids=[c[0] for c in CASES])
def test_bad_command_is_a_clear_error(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], case, change, argument, fragment
) -> None:
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        train.main(change(base(files, out), files))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert argument in err and fragment in err, err
    assert len(err.strip().splitlines()) <= 3, "one error, not a traceback"
    assert not out.exists(), "a refused command left an --out folder"


def test_a_finished_run_is_not_overwritten(files: dict[str, Path], finished_run: Path, capsys) -> None:
    before = (finished_run / "result.json").read_text()
    with pytest.raises(SystemExit):
        train.main(base(files, finished_run))
    err = capsys.readouterr().err
    assert "--out" in err and "already holds a run" in err and "--resume" in err
    assert (finished_run / "result.json").read_text() == before


def test_resume_refuses_a_changed_command(files: dict[str, Path], finished_run: Path, capsys) -> None:
    with pytest.raises(SystemExit):
        train.main(["--out", str(finished_run), "--resume", "--algo", "oc", "--seed", "5"])
    err = capsys.readouterr().err
    assert "--algo 'oc'" in err and "--seed 5" in err and "changes the run" in err


def test_the_command_works_after_every_error(files: dict[str, Path], tmp_path: Path) -> None:
    result = train.run(base(files, tmp_path / "ok"))
    assert result["num_timesteps"] >= 40 and (tmp_path / "ok" / "model.zip").is_file()


# --------------------------------------------------------------------------- constructor arguments
# (argument, a value out of range, the valid range as the message gives it); each case for each class that has it
COMMON_RANGES = [
    ("batch_size", 0, "an integer >= 1"),
    ("batch_size", 16.0, "an integer >= 1"),
    ("gradient_steps", 0, "an integer >= 1 or -1"),
    ("gradient_steps", -2, "an integer >= 1 or -1"),
    ("train_freq", 0, "an integer >= 1 or (n, unit)"),
    ("train_freq", (4, "epoch"), "unit one of ['step', 'episode']"),
    ("train_freq", (0, "step"), "an integer >= 1"),
    ("learning_rate", 0.0, "a number > 0 or a schedule"),
    ("learning_rate", float("inf"), "a finite number > 0"),
    ("learning_rate", lambda progress: -1e-3, "a schedule of rates >= 0"),
    ("gamma", 1.5, "a number in [0, 1]"),
    ("tau", 0.0, "a number in (0, 1]"),
    ("buffer_size", 0, "an integer >= 1"),
    ("learning_starts", -1, "an integer >= 0"),
    ("target_update_interval", 0, "an integer >= 1"),
    ("exploration_fraction", 0.0, "a number in (0, 1]"),  # SB3's LinearSchedule divides by it
    ("exploration_initial_eps", -0.1, "a number in [0, 1]"),
    ("exploration_final_eps", 1.5, "a number in [0, 1]"),
    ("max_grad_norm", 0.0, "a number > 0"),
    ("max_grad_norm", float("nan"), "a number > 0"),
    ("stats_window_size", 0, "an integer >= 1"),
    ("num_threads", -1, "an integer >= 0 or None"),
]
HIEM_RANGES = [
    ("max_option_steps", 0, "an integer >= 1"),
    ("alpha_initial", 1.5, "a number in [0, 1]"),
    ("alpha_final", -0.5, "a number in [0, 1]"),
    ("alpha_fraction", 2.0, "a number in [0, 1] or None"),
    ("fixed_alpha", 2.0, "a number in [0, 1] or None"),
    ("alpha_warmup_episodes", -1, "an integer >= 0"),
    ("alpha_decay_episodes", 10.5, "an integer >= 0"),
    ("exploration_decay_episodes", -3, "an integer >= 0"),
    ("high_exploration_rate", 1.1, "a number in [0, 1] or None"),
    ("proxy_exploration_rate", -0.1, "a number in [0, 1] or None"),
    ("termination_margin", -0.01, "a number >= 0"),
    ("deliberation_cost", -1.0, "a number >= 0"),
    ("approach_share", 0.0, "a number in (0, 1]"),
    ("approach_fraction", 1.5, "a number in (0, 1]"),
    ("intrinsic_threshold", 0.0, "a share in (0, 1]"),
]
OC_RANGES = [
    ("n_options", 0, "an integer >= 1"),
    ("termination_reg", -0.01, "a number >= 0"),
    ("entropy_coef", -0.01, "a number >= 0"),
]
RANGE_CASES = [
    *((cls, *case) for cls in ("HIEM", "OptionCritic") for case in COMMON_RANGES),
    *(("HIEM", *case) for case in HIEM_RANGES),
    *(("OptionCritic", *case) for case in OC_RANGES),
]


@pytest.mark.parametrize(
    ("cls", "argument", "value", "valid"), RANGE_CASES, ids=[f"{c[0]}-{c[1]}={c[2]!r}" for c in RANGE_CASES]
)
def test_out_of_range_arguments_are_refused_before_anything_is_built(
    tiny_env, monkeypatch: pytest.MonkeyPatch, cls: str, argument: str, value, valid: str
) -> None:
    algo = getattr(hiem_sb3, cls)

    def built(*args, **kwargs):
        raise AssertionError("the base class (env wrapper, schedules, then networks and replay) was reached")

    with monkeypatch.context() as m:
        m.setattr(OffPolicyAlgorithm, "__init__", built)
        with pytest.raises(ValueError) as error:
            algo("MultiInputPolicy", tiny_env, **{argument: value})
    message = str(error.value)
    assert argument in message and valid in message, message
    if not callable(value):
        assert repr(value) in message, message
    # the class still builds afterwards, with valid arguments
    algo("MultiInputPolicy", tiny_env, buffer_size=100, policy_kwargs={"net_arch": 8})


def test_hiem_train_names_an_out_of_range_hyperparameter(files: dict[str, Path], tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    with pytest.raises(SystemExit):
        train.main([*base(files, out), "--params", "batch_size:0"])
    err = capsys.readouterr().err
    assert "batch_size must be an integer >= 1, got 0" in err and len(err.strip().splitlines()) <= 3, err
    assert not out.exists()
