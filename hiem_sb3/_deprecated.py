"""Old import paths of the privileged code, kept for one release with a DeprecationWarning.

The oracles, the imitation teachers and :class:`~hiem_sb3.privileged.OraclePolicy` moved from
``hiem_sb3.common`` to :mod:`hiem_sb3.privileged`. The old paths still work, but ``hiem_sb3.common``
itself must not import the privileged package (the boundary ``tests/test_privileged.py`` checks),
so the aliases are served from here, installed by ``hiem_sb3/__init__.py``:

- old *modules* (``hiem_sb3.common.oracles``, ``hiem_sb3.common.imitation``): a finder on
  ``sys.meta_path`` that answers only those names and hands out the new module object itself,
  so ``from hiem_sb3.common.oracles import DecomposedPolicy`` gives the same class;
- an old *attribute* of a module that stays (``hiem_sb3.common.baselines.OraclePolicy``): a
  module ``__getattr__`` (PEP 562) set on that module from here, so its source has no import of
  the privileged package, and it loads the new module only when the old name is asked for.

Remove this module, and its call in ``hiem_sb3/__init__.py``, in the release after 0.1.0.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings
from collections.abc import Callable, Sequence
from types import ModuleType
from typing import Any

#: old module name -> new module name
MOVED_MODULES = {
    "hiem_sb3.common.oracles": "hiem_sb3.privileged.oracles",
    "hiem_sb3.common.imitation": "hiem_sb3.privileged.imitation",
}
#: (module that stays, attribute) -> module the attribute moved to
MOVED_ATTRIBUTES = {
    ("hiem_sb3.common.baselines", "OraclePolicy"): "hiem_sb3.privileged",
}
_patched: set[str] = set()  # modules whose __getattr__ serves their moved attributes


def _warn(old: str, new: str) -> None:
    # stacklevel 3: past this helper and its caller, to the user's import line (warnings skips
    # importlib's own frames when it counts)
    warnings.warn(
        f"{old} moved to {new}; the old path will be removed in the next release",
        DeprecationWarning,
        stacklevel=3,
    )


class _AliasLoader(importlib.abc.Loader):
    """Loads an old module name as the new module object (no copy: same classes, same state)."""

    def __init__(self, new_name: str) -> None:
        self.new_name = new_name
        self._own_spec: importlib.machinery.ModuleSpec | None = None

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        """The new module, imported if needed.

        :param spec: the old name's spec
        """
        _warn(spec.name, self.new_name)
        module = importlib.import_module(self.new_name)
        self._own_spec = module.__spec__
        return module

    def exec_module(self, module: ModuleType) -> None:
        """Nothing to run (the new module was executed when it was imported) but to give the module
        its own ``__spec__`` back: importlib set it to the old name's (``importlib.reload`` reads it).

        :param module: the new module
        """
        if self._own_spec is not None:
            module.__spec__ = self._own_spec


class MovedModuleFinder(importlib.abc.MetaPathFinder):
    """A ``sys.meta_path`` finder that answers the old names of moved modules, and no other name.

    :param moved: old module name -> new module name
    """

    def __init__(self, moved: dict[str, str]) -> None:
        self.moved = dict(moved)

    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        """A spec whose loader returns the new module, for an old name; None for any other.

        :param fullname: the module name being imported
        :param path: the parent package's ``__path__`` (unused)
        :param target: the module being reloaded, if any (unused)
        """
        new_name = self.moved.get(fullname)
        if new_name is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(new_name))


def _moved_attribute(module_name: str, previous: Callable[[str], Any] | None) -> Callable[[str], Any]:
    """A module ``__getattr__`` that serves the module's moved attributes, with a warning.

    :param module_name: the module that stays
    :param previous: the module's own ``__getattr__``, asked for any other name
    """

    def __getattr__(name: str) -> Any:
        new_name = MOVED_ATTRIBUTES.get((module_name, name))
        if new_name is None:
            if previous is not None:
                return previous(name)
            raise AttributeError(f"module {module_name!r} has no attribute {name!r}")
        warnings.warn(
            f"{module_name}.{name} moved to {new_name}.{name}; the old path will be removed in the next release",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(importlib.import_module(new_name), name)

    return __getattr__


def install() -> None:
    """Serve the old paths (idempotent): the finder first on ``sys.meta_path``, then the moved attributes.

    The finder goes first so that an old name never resolves to a stale file left by an older install.
    """
    if not any(isinstance(f, MovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, MovedModuleFinder(MOVED_MODULES))
    for module_name in sorted({m for m, _ in MOVED_ATTRIBUTES} - _patched):
        module = importlib.import_module(module_name)
        module.__dict__["__getattr__"] = _moved_attribute(module_name, module.__dict__.get("__getattr__"))
        _patched.add(module_name)
