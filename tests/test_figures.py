"""docs/figures.py: the one script that draws the README's and the documentation's pictures."""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
SCRIPT = DOCS / "figures.py"
IMAGE_SUFFIXES = (".png", ".gif", ".jpg", ".jpeg", ".svg")
# ![alt](path "title"), <img src="path">, MyST's ```{image} path / :::{figure} path, reST's .. image:: path
_IMAGE_REFS = (
    re.compile(r"!\[[^\]]*\]\(\s*<?([^)\s>]+)"),
    re.compile(r"<img\b[^>]*\bsrc=[\"']([^\"']+)[\"']", re.IGNORECASE),
    re.compile(r"^\s*(?:`{3,}|:{3,})\{(?:image|figure)\}\s+(\S+)", re.MULTILINE),
    re.compile(r"^\s*\.\.\s+(?:image|figure)::\s+(\S+)", re.MULTILINE),
)


@pytest.fixture(scope="module")
def figures():
    spec = importlib.util.spec_from_file_location("figures", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["figures"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop("figures", None)


def pages() -> list[Path]:
    """README.md and the documentation's pages, as they are now (others edit them)."""
    found = [p for p in DOCS.rglob("*") if p.suffix in (".md", ".rst") and "_build" not in p.parts]
    return [ROOT / "README.md", *sorted(found)]


def image_refs(page: Path) -> list[tuple[str, Path]]:
    """The local images ``page`` shows: (as written, resolved path)."""
    text = page.read_text(encoding="utf-8")
    refs = []
    for pattern in _IMAGE_REFS:
        for ref in pattern.findall(text):
            ref = ref.split("#")[0].split("?")[0]
            if "://" in ref or not ref.lower().endswith(IMAGE_SUFFIXES):
                continue
            # Sphinx reads a leading "/" as the source folder (docs/)
            path = DOCS / ref.lstrip("/") if ref.startswith("/") and page != ROOT / "README.md" else page.parent / ref
            refs.append((ref, path.resolve()))
    return refs


def check_picture(path: Path, min_width: int = 400, min_height: int = 200) -> np.ndarray:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    img = cv2.imread(str(path))
    assert img is not None and img.shape[1] >= min_width and img.shape[0] >= min_height, (path, img.shape)
    assert float(img.std()) > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 5, f"{path} is blank"
    return img


def test_a_bad_only_name_exits_with_the_valid_names():
    # as a user runs it: argparse rejects the name before anything heavy is imported
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--only", "apartment_mpa"], capture_output=True, text=True, timeout=60
    )
    assert out.returncode != 0
    assert "invalid choice: 'apartment_mpa'" in out.stderr
    for name in ("apartment_map", "table1_trajectories", "hiem_apartment_episode", "table1_paper_budget_curves"):
        assert name in out.stderr


def test_out_must_be_a_folder(figures, tmp_path, capsys):
    (tmp_path / "file.png").write_bytes(b"x")
    with pytest.raises(SystemExit):
        figures.main(["--only", "table1_learning_curves", "--out", str(tmp_path / "file.png")])
    assert "is a file, not a folder" in capsys.readouterr().err


def test_cheap_figures_are_sensible_pngs(figures, tmp_path, monkeypatch):
    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(DOCS / "table1_results.json", data / "table1_results.json")
    # a paper-budget results.json has the laptop one's shape: the laptop run stands in for it
    shutil.copy(DOCS / "table1_results.json", data / "table1_paper_budget.json")
    monkeypatch.setattr(figures, "DATA_DIR", data)
    out = tmp_path / "out" / "new"  # created on demand
    written = figures.main(["--only", "table1_learning_curves", "table1_paper_budget_curves", "--out", str(out)])
    assert written == [out / "table1_learning_curves.png", out / "table1_paper_budget_curves.png"]
    img = check_picture(written[0], min_width=1000, min_height=400)
    assert img.shape[1] > 2 * img.shape[0]  # two panels side by side, and the legend
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in written)  # no partial files left


def test_a_missing_input_names_the_file_and_its_command_and_draws_nothing(figures, tmp_path, monkeypatch):
    monkeypatch.setattr(figures, "DATA_DIR", tmp_path / "empty")
    out = tmp_path / "out"
    # the map needs no input, but the run stops before anything is drawn
    with pytest.raises(SystemExit, match=r"table1_trajectories needs .*table1_results\.json.*hiem-reproduce"):
        figures.main(["--only", "apartment_map", "table1_trajectories", "--out", str(out)])
    assert not out.exists()


def test_the_paper_budget_curves_are_skipped_without_their_file(figures, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(figures, "DATA_DIR", tmp_path)
    assert figures.main(["--only", "table1_paper_budget_curves", "--out", str(tmp_path)]) == []
    said = capsys.readouterr().out
    assert "skipped table1_paper_budget_curves" in said and "table1_paper_budget.json" in said
    assert "hiem-reproduce --budget paper" in said
    assert list(tmp_path.iterdir()) == []


def test_the_paper_budget_progress_draws_every_published_curve(figures, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(figures, "DATA_DIR", tmp_path)
    # no published curves yet: skipped, naming the command that publishes them
    assert figures.main(["--only", "table1_paper_budget_progress", "--out", str(tmp_path)]) == []
    assert "paper_budget.sh --publish" in capsys.readouterr().out
    curves = tmp_path / "table1_paper_budget"
    (curves / "superseded").mkdir(parents=True)

    def write(path, spls):
        points = [
            {
                "timesteps": 4_000_000 * (k + 1),
                "episodes": 10_000 * (k + 1),
                "wall_s": 600.0 * (k + 1),
                "spl": spl,
                "success_rate": 2 * spl,
            }
            for k, spl in enumerate(spls)
        ]
        path.write_text("".join(json.dumps(p) + "\n" for p in points))

    write(curves / "methods_proxy_seed0.jsonl", [0.05, 0.08, 0.1])
    write(curves / "methods_h-dqn_seed0.jsonl", [0.09])
    write(curves / "superseded" / "methods_h-dqn_seed0_paper_text.jsonl", [0.08, 0.12])
    assert figures._run_label("h-dqn_seed0_paper_text", "superseded") == "h-dqn, seed 0, superseded (paper text)"
    written = figures.main(["--only", "table1_paper_budget_progress", "--out", str(tmp_path / "out")])
    img = check_picture(written[0], min_width=1000, min_height=400)
    # three runs in three colours, beside black text on white
    colours = {tuple(c) for c in img.reshape(-1, 3)[::7] if len(set(c)) > 1 and c.max() - c.min() > 80}
    assert len(colours) >= 3


def test_a_failed_drawing_leaves_the_old_picture(figures, tmp_path, monkeypatch):
    old = tmp_path / "apartment_map.png"
    old.write_bytes(b"the old picture")

    def fails_half_way(path: Path) -> None:
        path.write_bytes(b"half a picture")
        raise RuntimeError("drawing failed")

    broken = figures.Figure("apartment_map", "apartment_map.png", fails_half_way, "broken")
    monkeypatch.setitem(figures.FIGURES, "apartment_map", broken)
    with pytest.raises(RuntimeError, match="drawing failed"):
        figures.main(["--only", "apartment_map", "--out", str(tmp_path)])
    assert old.read_bytes() == b"the old picture"
    assert [p.name for p in tmp_path.iterdir()] == ["apartment_map.png"]


def test_every_image_the_pages_show_is_in_docs_and_drawn_by_the_script(figures):
    outputs = {f.output: name for name, f in figures.FIGURES.items()}
    shown: dict[str, list[str]] = {}
    problems = []
    for page in pages():
        for ref, path in image_refs(page):
            where = f"{page.relative_to(ROOT)} shows {ref}"
            shown.setdefault(path.name, []).append(str(page.relative_to(ROOT)))
            if path.parent != DOCS:
                problems.append(f"{where}, which is not in docs/")
            elif not path.is_file():
                problems.append(f"{where}, which does not exist (python docs/figures.py draws the registered ones)")
            if path.name not in outputs:
                problems.append(f"{where}, which no figure of docs/figures.py draws")
    assert shown, "no image found in README.md or docs/*.md: the reference patterns are broken"
    assert not problems, "\n".join(problems)


def test_every_image_in_docs_comes_from_the_script(figures):
    outputs = {f.output for f in figures.FIGURES.values()}
    images = sorted(p.name for p in DOCS.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    assert [name for name in images if name not in outputs] == []
    # and every figure whose inputs are committed has been drawn
    for f in figures.FIGURES.values():
        if all(i.path.is_file() for i in f.inputs):
            assert (DOCS / f.output).is_file(), f"{f.output} is missing: python docs/figures.py --only {f.name}"


def test_trajectory_panels_list_the_target_not_every_object(tiny_env):
    from hiem_envs.viz import env_picture

    tiny_env.reset(seed=0, options={"target": "television"})
    path = [tuple(int(v) for v in tiny_env.unwrapped.pose)]
    full = env_picture(tiny_env, path)
    short = env_picture(tiny_env, path, legend_objects=False)
    assert {e.text for e in full.legend if e.kind == "object"} == {"television", "tv_stand", "plant"}
    assert [e.text for e in short.legend if e.kind == "object"] == ["television"]
    # the rest of the legend (start, end, goal cells) stays
    assert [e for e in short.legend if e.kind != "object"] == [e for e in full.legend if e.kind != "object"]
    assert short.legend_box[2] <= full.legend_box[2]


def test_the_paper_budget_options_figure_plots_each_statistic_where_it_is_recorded(figures, tmp_path, monkeypatch):
    monkeypatch.setattr(figures, "DATA_DIR", tmp_path)
    curves = tmp_path / "table1_paper_budget"
    curves.mkdir()

    def point(k, options):
        return {
            "timesteps": 1_000_000 * (k + 1),
            "episodes": 10_000 * (k + 1),
            "wall_s": 60.0 * (k + 1),
            "spl": 0.1,
            "success_rate": 0.5,
            **({"options": options} if options else {}),
        }

    decisions = {"beta_keep": 0.3, "beta_switch": 0.6}
    hiem = {
        "train": {
            "ends": {"head": 0.8},
            "length_mean": 1.5,
            "extrinsic_success_rate": 0.25,
            "head_decisions": decisions,
        }
    }
    hdqn = {"train": {"ends": {"head": 0.0}, "length_mean": 9.0, "extrinsic_success_rate": None}}
    for name, options in (("hiem", hiem), ("h-dqn", hdqn), ("dqn", None)):
        lines = [json.dumps(point(k, options)) for k in range(3)]
        (curves / f"methods_{name}_seed0.jsonl").write_text("\n".join(lines) + "\n")
    written = figures.main(["--only", "table1_paper_budget_options", "--out", str(tmp_path / "out")])
    img = check_picture(written[0], min_width=1000, min_height=1500)
    assert img.shape[0] == 5 * 520  # five statistics, one band each
    # the first band: the runs sorted by name put h-dqn first (blue), hiem second (orange) at 0.8 of the axis
    orange = np.all(np.abs(img[:520, 70:630].astype(int) - (14, 127, 255)) < 30, axis=2)  # BGR
    rows = np.nonzero(orange.any(axis=1))[0]
    assert rows.size and abs(float(np.median(rows)) - (460 - 410 * 0.8)) < 6
    # the third band (Q_l^e's reached share) has HIEM alone: no blue in its plot area
    blue = np.all(np.abs(img[1040 + 50 : 1040 + 460, 70:630].astype(int) - (180, 119, 31)) < 30, axis=2)
    assert not blue.any()
    (curves / "methods_hiem_seed0.jsonl").unlink()
    (curves / "methods_h-dqn_seed0.jsonl").unlink()
    with pytest.raises(ValueError, match="no curve with option statistics"):
        figures.main(["--only", "table1_paper_budget_options", "--out", str(tmp_path / "out")])
