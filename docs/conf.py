"""Sphinx configuration of the hiem documentation (furo, MyST Markdown pages, autodoc).

Build: ``python -m sphinx -W -b html docs docs/_build/html``. The build needs no network. Links into the docs of
Stable-Baselines3, Gymnasium, NumPy, PyTorch and Python (intersphinx) need their inventories from the web, so they
are on only with ``HIEM_DOCS_ONLINE=1``; offline, such names stay plain code.
"""

import os
import re
import sys
from pathlib import Path

from sphinx.application import Sphinx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import hiem_sb3  # noqa: E402  (the working tree's, not an installed copy)

project = "hiem"
author = "hiem contributors"
copyright = "hiem contributors"
release = version = hiem_sb3.__version__

extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.intersphinx"]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
# docs/ also holds the pictures and JSON results that the pages (and other code) read
exclude_patterns = ["_build", "**/.ipynb_checkpoints"]

html_theme = "furo"
html_title = f"hiem {release}"

myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 4

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"show-inheritance": True}

intersphinx_mapping: dict[str, tuple[str, None]] = {}
if os.environ.get("HIEM_DOCS_ONLINE") == "1":
    intersphinx_mapping = {
        "python": ("https://docs.python.org/3", None),
        "numpy": ("https://numpy.org/doc/stable/", None),
        "torch": ("https://docs.pytorch.org/docs/stable/", None),
        "gymnasium": ("https://gymnasium.farama.org/", None),
        "sb3": ("https://stable-baselines3.readthedocs.io/en/master/", None),
    }


# benchmarks/README.md links its set-up notes as SETUP.md, beside it; in the site they are the benchmarks-setup page
_INCLUDE_LINKS = {"benchmarks/README.md": {"](SETUP.md)": "](benchmarks-setup.md)"}}


def _fix_include_links(app: Sphinx, relative_path: Path, parent_docname: str, content: list[str]) -> None:
    """Point the links of an included file at the pages that include their targets.

    :param app: the Sphinx application
    :param relative_path: the included file, relative to the source folder
    :param parent_docname: the page that includes it
    :param content: the file's text, one string, replaced in place
    """
    for name, links in _INCLUDE_LINKS.items():
        if Path(relative_path).as_posix().endswith(name):
            for old, new in links.items():
                content[0] = content[0].replace(old, new)


_HEADING = re.compile(r"^(\s*)#{2,3} (\S.*)$")


def _markdown_headings(app: Sphinx, what: str, name: str, obj: object, options: object, lines: list[str]) -> None:
    """Turn the Markdown headings of Gymnasium-style env docstrings (``## Action Space``) into rubrics.

    Constants documented with ``autodata`` keep only the text the page gives, not their type's docstring.

    :param app: the Sphinx application
    :param what: the kind of object
    :param name: its full name
    :param obj: the object
    :param options: the directive's options
    :param lines: the docstring's lines, edited in place
    """
    if what == "data" and getattr(obj, "__doc__", None) == type(obj).__doc__:
        lines[:] = []  # a constant without a doc comment: not its type's docstring (dict, tuple, ...)
        return
    if what != "class":
        return
    out: list[str] = []
    for line in lines:
        match = _HEADING.match(line)
        if match:
            out += ["", f"{match.group(1)}.. rubric:: {match.group(2)}", ""]
        else:
            out.append(line)
    lines[:] = out


def setup(app: Sphinx) -> None:
    """Connect the two hooks above.

    :param app: the Sphinx application
    """
    app.connect("include-read", _fix_include_links)
    app.connect("autodoc-process-docstring", _markdown_headings)
