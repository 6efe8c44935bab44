"""examples/paper_budget.sh --pack / --unpack: a run folder carried to a new machine resumes from its checkpoint."""

import json
import subprocess
import tarfile
from pathlib import Path

import pytest

from hiem_sb3.common.checkpoints import latest_checkpoint

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "paper_budget.sh"


def fake_run_folder(out: Path) -> None:
    """A paper-budget folder: a finished run (result, model) and one in training with two checkpoints."""
    (out / "settings.json").parent.mkdir(parents=True)
    (out / "settings.json").write_text('{"budget": "paper"}\n')
    (out / "episodes.json").write_text("[]\n")
    done = out / "methods" / "proxy" / "seed0"
    done.mkdir(parents=True)
    (done / "curve.jsonl").write_text('{"episodes": 10000, "sr": 0.4}\n')
    (done / "result.json").write_text('{"sr": 0.47}\n')
    (done / "model.zip").write_bytes(b"proxy model")
    running = out / "methods" / "h-dqn" / "seed0"
    (running / "checkpoints").mkdir(parents=True)
    (running / "curve.jsonl").write_text('{"episodes": 10000, "sr": 0.37}\n')
    for steps in (1_000_000, 2_000_000):
        ckpt = running / "checkpoints" / f"ckpt_{steps:012d}"
        ckpt.mkdir()
        for name in ("model.zip", "state.pkl", "replay_buffer.pkl"):
            (ckpt / name).write_bytes(f"{name} at {steps}".encode())
    (running / "checkpoints" / "latest.json").write_text(
        json.dumps({"checkpoint": "ckpt_000002000000", "num_timesteps": 2_000_000}) + "\n"
    )


def script(*args: str, out: Path, docs: Path) -> subprocess.CompletedProcess[str]:
    env = {"OUT": str(out), "DOCS": str(docs), "PATH": "/usr/bin:/bin"}
    return subprocess.run(["bash", str(SCRIPT), *args], env=env, capture_output=True, text=True, check=True)


@pytest.mark.skipif(not SCRIPT.is_file(), reason="examples/ not in this checkout")
def test_pack_keeps_latest_checkpoint_and_unpack_resumes_from_it(tmp_path: Path) -> None:
    out, docs = tmp_path / "run", tmp_path / "docs"
    fake_run_folder(out)
    script("--pack", out=out, docs=docs)
    state = docs / "table1_paper_budget" / "run_state.tar.gz"
    with tarfile.open(state) as tar:
        names = set(tar.getnames())
    assert "./methods/h-dqn/seed0/checkpoints/ckpt_000002000000/replay_buffer.pkl" in names
    assert not any("ckpt_000001000000" in n for n in names), "only the latest checkpoint is packed"
    assert "./methods/proxy/seed0/model.zip" in names and "./settings.json" in names
    # --pack publishes too: the curves and the finished run's result
    assert (docs / "table1_paper_budget" / "methods_proxy_seed0.result.json").read_text() == '{"sr": 0.47}\n'
    assert (docs / "table1_paper_budget" / "methods_h-dqn_seed0.jsonl").is_file()

    # a shorter curve (the same run started again elsewhere) doesn't replace a longer published one
    published = docs / "table1_paper_budget" / "methods_proxy_seed0.jsonl"
    published.write_text('{"episodes": 10000, "sr": 0.4}\n{"episodes": 20000, "sr": 0.5}\n')
    script("--publish", out=out, docs=docs)
    assert published.read_text().count("\n") == 2
    (out / "methods" / "proxy" / "seed0" / "curve.jsonl").write_text("a\nb\nc\n")
    script("--publish", out=out, docs=docs)
    assert published.read_text() == "a\nb\nc\n"

    fresh = tmp_path / "new_machine"
    script("--unpack", out=fresh, docs=docs)
    ckpt = latest_checkpoint(fresh / "methods" / "h-dqn" / "seed0")
    assert ckpt is not None and ckpt.name == "ckpt_000002000000"
    assert (ckpt / "replay_buffer.pkl").read_bytes() == b"replay_buffer.pkl at 2000000"
    assert (fresh / "methods" / "proxy" / "seed0" / "result.json").read_text() == '{"sr": 0.47}\n'

    # a folder that already holds a run is never overwritten by an older pack
    (fresh / "methods" / "h-dqn" / "seed0" / "curve.jsonl").write_text("newer\n")
    script("--unpack", out=fresh, docs=docs)
    assert (fresh / "methods" / "h-dqn" / "seed0" / "curve.jsonl").read_text() == "newer\n"
