"""The Sphinx site builds offline with warnings as errors and documents every public name."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from sphinx.util.inventory import InventoryFile  # sphinx, furo and myst-parser are in the tests extra

import hiem_envs
import hiem_sb3

DOCS = Path(__file__).resolve().parent.parent / "docs"


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The site built by the command the docs give, offline (no intersphinx), into a fresh folder."""
    out = tmp_path_factory.mktemp("site")
    env = {key: value for key, value in os.environ.items() if key != "HIEM_DOCS_ONLINE"}
    done = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "-b", "html", "-q", str(DOCS), str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert done.returncode == 0, f"sphinx -W failed:\n{done.stdout}\n{done.stderr}"
    return out


def inventory_names(site: Path) -> set[str]:
    """Every Python object name in the site's ``objects.inv``."""
    with open(site / "objects.inv", "rb") as f:
        inventory = InventoryFile.load(f, "", lambda base, uri: uri)
    return {name for kind, entries in inventory.items() if kind.startswith("py:") for name in entries}


@pytest.mark.slow
@pytest.mark.parametrize("module", [hiem_envs, hiem_sb3], ids=lambda m: m.__name__)
def test_inventory_names_every_public_name(site: Path, module) -> None:
    names = inventory_names(site)
    missing = [f"{module.__name__}.{name}" for name in module.__all__ if f"{module.__name__}.{name}" not in names]
    assert not missing, f"not in the API reference: {missing}"


@pytest.mark.slow
def test_pages_are_built(site: Path) -> None:
    pages = {"index", "getting-started", "environment", "algorithms", "training", "reproducing", "benchmarks", "api"}
    built = {p.stem for p in site.glob("*.html")}
    assert pages <= built, sorted(pages - built)
    # the included changelog and benchmark notes carry their text into the site
    changelog = (DOCS.parent / "CHANGELOG.md").read_text()
    first_release = next(line[3:].strip() for line in changelog.splitlines() if line.startswith("## "))
    assert first_release in (site / "changelog.html").read_text()
    assert "first-env-of-a-process" in (site / "benchmarks.html").read_text()  # benchmarks/README.md's text
