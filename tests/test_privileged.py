"""The privileged package's boundary (issue 23): read statically, and the old import paths for one release.

``hiem_sb3.privileged`` holds everything that reads env state the agent never sees (the Oracle,
the decomposed oracles, the imitation teachers). The RL code (``hiem_sb3.common``, ``hiem``,
``dqn``, ``option_critic``) must not import it: every module there is parsed with :mod:`ast` and
its imports (absolute, relative, ``importlib`` strings) are resolved and checked. The runtime
side (no teacher object or table reachable from a built RL model) is in ``tests/test_imitation.py``.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import shutil
import sys
import warnings
from pathlib import Path

import pytest

import hiem_sb3
from hiem_sb3 import _deprecated

ROOT = Path(hiem_sb3.__file__).resolve().parent.parent
PRIVILEGED = "hiem_sb3.privileged"
#: the RL packages that must not import the privileged one
RL_PACKAGES = ("common", "hiem", "dqn", "option_critic")
#: calls whose first string argument names a module
IMPORT_CALLS = ("import_module", "__import__", "find_spec")


def _resolve(name: str, level: int, package: str) -> str:
    """The absolute module a relative import ``level`` dots up from ``package`` names."""
    if level == 0:
        return name
    parts = package.split(".")
    base = ".".join(parts[: len(parts) - level + 1])
    return f"{base}.{name}" if name else base


def _call_name(func: ast.expr) -> str:
    return func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""


def imported_modules(source: str, module: str, is_package: bool = False) -> set[str]:
    """Every module a source file imports: ``import``, ``from ... import`` (relative ones resolved,
    each imported name also taken as a possible submodule) and string arguments of ``importlib``
    calls (``import_module``, ``__import__``, ``find_spec``; relative ones resolved against their
    ``package=`` or the file's package).

    :param source: the file's source
    :param module: the file's module name (``hiem_sb3.common.frames``)
    :param is_package: the file is a package's ``__init__.py``
    """
    package = module if is_package else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(node.module or "", node.level, package)
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Call) and _call_name(node.func) in IMPORT_CALLS and node.args:
            name = _constant(node.args[0])
            if name is None:
                continue
            given = [_constant(k.value) for k in node.keywords if k.arg == "package"] + [
                _constant(a) for a in node.args[1:2]
            ]
            anchor = next((g for g in given if g), package)
            level = len(name) - len(name.lstrip("."))
            found.add(_resolve(name[level:], level, anchor))
    return found


def _constant(node: ast.expr) -> str | None:
    return node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None


def names(module: str, root: str) -> bool:
    """Whether ``module`` is ``root`` or inside it."""
    return module == root or module.startswith(f"{root}.")


def module_name(path: Path, root: Path) -> str:
    """The dotted module name of a file under ``root`` (a package's ``__init__.py``: the package)."""
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def rl_modules(root: Path = ROOT) -> list[tuple[Path, str]]:
    """Every module file of the RL packages, with its module name.

    :param root: the folder holding ``hiem_sb3``
    """
    paths = [p for sub in RL_PACKAGES for p in sorted((root / "hiem_sb3" / sub).rglob("*.py"))]
    return [(p, module_name(p, root)) for p in paths]


def privileged_imports(path: Path, module: str) -> list[str]:
    """The modules of the privileged package that the file at ``path`` imports."""
    found = imported_modules(path.read_text(), module, is_package=path.name == "__init__.py")
    return sorted(m for m in found if names(m, PRIVILEGED))


# ----------------------------------------------------------------------------- the boundary, read statically
def test_rl_packages_do_not_import_the_privileged_package() -> None:
    modules = rl_modules()
    for sub in RL_PACKAGES:  # the scan sees every package (a wrong root would pass vacuously)
        assert any(name.startswith(f"hiem_sb3.{sub}.") for _, name in modules), sub
    offenders = {name: imports for path, name in modules if (imports := privileged_imports(path, name))}
    assert offenders == {}


PLANTED = [
    ("import hiem_sb3.privileged.oracles", "hiem_sb3.common.frames"),
    ("from hiem_sb3.privileged.oracles import DecomposedPolicy", "hiem_sb3.hiem.policies"),
    ("from hiem_sb3 import privileged", "hiem_sb3.dqn.dqn"),
    ("from ..privileged import imitation", "hiem_sb3.common.frames"),
    ("from .. import privileged", "hiem_sb3.option_critic.policies"),
    ("from ...privileged.oracles import SubgoalMaps", "hiem_sb3.hiem.sub.mod"),
    ("def f():\n    from hiem_sb3.privileged import OraclePolicy", "hiem_sb3.common.frames"),
    ("import importlib\nimportlib.import_module('hiem_sb3.privileged.oracles')", "hiem_sb3.common.frames"),
    ("from importlib import import_module\nimport_module('..privileged', 'hiem_sb3.common')", "hiem_sb3.common.x"),
    ("importlib.import_module('.privileged', package='hiem_sb3')", "hiem_sb3.common.frames"),
    ("__import__('hiem_sb3.privileged')", "hiem_sb3.dqn.buffers"),
]


@pytest.mark.parametrize(("source", "module"), PLANTED)
def test_the_boundary_check_finds_a_planted_import(source: str, module: str, tmp_path: Path) -> None:
    path = tmp_path / "planted.py"
    path.write_text(f'"""A module of the RL code."""\n\nimport numpy as np\n\n{source}\n')
    assert privileged_imports(path, module) != []
    # the same file without the planted line is clean, and so is one that only names the package in prose
    path.write_text('"""Uses no :mod:`hiem_sb3.privileged` code."""\n\nimport numpy as np\nfrom . import frames\n')
    assert privileged_imports(path, module) == []


def test_the_boundary_check_catches_a_planted_file_in_the_tree(tmp_path: Path) -> None:
    # a copy of the RL packages, with one module added that imports the oracles: the real scan finds it alone
    for sub in RL_PACKAGES:
        skip = shutil.ignore_patterns("__pycache__")
        shutil.copytree(ROOT / "hiem_sb3" / sub, tmp_path / "hiem_sb3" / sub, ignore=skip)
    (tmp_path / "hiem_sb3" / "dqn" / "planted.py").write_text("from ..privileged.oracles import DecomposedPolicy\n")
    found = {name: imports for path, name in rl_modules(tmp_path) if (imports := privileged_imports(path, name))}
    assert list(found) == ["hiem_sb3.dqn.planted"]
    assert "hiem_sb3.privileged.oracles" in found["hiem_sb3.dqn.planted"]


def test_relative_imports_resolve_as_python_does() -> None:
    for name, package in [("..privileged", "hiem_sb3.common"), (".frames", "hiem_sb3.common"), ("...x.y", "a.b.c")]:
        level = len(name) - len(name.lstrip("."))
        assert _resolve(name[level:], level, package) == importlib.util.resolve_name(name, package), name
    assert "hiem_sb3.common.frames" in imported_modules("from . import frames", "hiem_sb3.common", is_package=True)


def test_the_repository_uses_the_new_paths_only() -> None:
    # nothing in the repository still imports an old path (they are for users, for one release)
    old = set(_deprecated.MOVED_MODULES) | {f"{m}.{a}" for m, a in _deprecated.MOVED_ATTRIBUTES}
    files = [p for d in ("hiem_sb3", "benchmarks", "examples", "tests") for p in sorted((ROOT / d).rglob("*.py"))]
    files = [p for p in files if p.name not in ("_deprecated.py", Path(__file__).name)]
    assert len(files) > 50
    users = {
        str(p.relative_to(ROOT)): hits
        for p in files
        if (hits := sorted(imported_modules(p.read_text(), module_name(p, ROOT), p.name == "__init__.py") & old))
    }
    assert users == {}


# ----------------------------------------------------------------------------- the old paths, for one release
@pytest.mark.parametrize(("old", "new"), sorted(_deprecated.MOVED_MODULES.items()))
def test_old_module_paths_warn_and_give_the_same_module(old: str, new: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delitem(sys.modules, old, raising=False)  # a first import, as in a fresh interpreter
    parent, _, child = old.rpartition(".")
    monkeypatch.delattr(sys.modules[parent], child, raising=False)
    with pytest.warns(DeprecationWarning, match=new):
        module = importlib.import_module(old)
    assert module is importlib.import_module(new)
    assert sys.modules[old] is module
    assert module.__spec__.name == new  # the alias import leaves the module's own spec
    assert all(getattr(module, name) is getattr(importlib.import_module(new), name) for name in module.__all__)


def test_old_module_paths_work_with_from_imports(monkeypatch: pytest.MonkeyPatch) -> None:
    for old in _deprecated.MOVED_MODULES:
        monkeypatch.delitem(sys.modules, old, raising=False)
        monkeypatch.delattr(sys.modules["hiem_sb3.common"], old.rpartition(".")[2], raising=False)
    from hiem_sb3.privileged import imitation as new_imitation
    from hiem_sb3.privileged.oracles import DecomposedPolicy as New

    with pytest.warns(DeprecationWarning, match="hiem_sb3.privileged.oracles") as record:
        from hiem_sb3.common.oracles import DecomposedPolicy
    assert record[0].filename == __file__  # the warning points at the importing line
    with pytest.warns(DeprecationWarning, match="hiem_sb3.privileged.imitation"):
        from hiem_sb3.common import imitation
    assert DecomposedPolicy is New
    assert imitation is new_imitation


def test_old_oracle_policy_path_warns_and_gives_the_same_class() -> None:
    with pytest.warns(DeprecationWarning, match=r"hiem_sb3\.privileged\.OraclePolicy") as record:
        from hiem_sb3.common.baselines import OraclePolicy
    assert record[0].filename == __file__
    assert OraclePolicy is hiem_sb3.privileged.OraclePolicy is hiem_sb3.OraclePolicy
    assert OraclePolicy.__module__ == "hiem_sb3.privileged.oracle_policy"
    assert "OraclePolicy" in hiem_sb3.__all__


def test_the_aliases_answer_only_the_moved_names() -> None:
    import hiem_sb3.common.baselines as baselines

    finder = _deprecated.MovedModuleFinder(_deprecated.MOVED_MODULES)
    assert finder.find_spec("hiem_sb3.common.frames", None) is None
    assert finder.find_spec("hiem_sb3.common.oracles", None) is not None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an unknown attribute is an AttributeError, with no warning
        with pytest.raises(AttributeError, match="no attribute 'NoSuchPolicy'"):
            baselines.NoSuchPolicy  # noqa: B018
        with pytest.raises(ModuleNotFoundError):
            importlib.import_module("hiem_sb3.common.no_such_module")
    _deprecated.install()  # idempotent: one finder, one __getattr__ layer
    assert sum(isinstance(f, _deprecated.MovedModuleFinder) for f in sys.meta_path) == 1
    with pytest.warns(DeprecationWarning) as record:
        baselines.OraclePolicy  # noqa: B018
    assert len(record) == 1
