"""Lazy package exports and the old module paths of dhmlite 0.1, kept for one release.

A package's ``__init__`` names what it exports and from which module; the module is
imported on first use (PEP 562), so ``import dhmlite.model`` or a command's ``--help``
does not import torch. :func:`install_aliases` maps the 0.1 module paths (for example
``dhmlite.model.pose``) onto their new homes, with a :class:`DeprecationWarning` on first
use.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types
import warnings


def lazy_exports(namespace: dict, exports: dict[str, tuple[str, ...]], deprecated: dict[str, str] | None = None):
    """``(__getattr__, __dir__)`` for a package whose names live in its modules.

    Args:
        namespace: the package's ``globals()``; a name is cached there once loaded.
        exports: module -> the public names it defines.
        deprecated: name -> its new module, for names that moved out of this package:
            they still resolve, with a :class:`DeprecationWarning` naming the new home.
    """
    package = namespace["__name__"]
    deprecated = deprecated or {}
    exports = {name: module for module, names in exports.items() for name in names}

    def __getattr__(name: str):
        if name in exports:
            value = getattr(importlib.import_module(exports[name]), name)
            namespace[name] = value
            return value
        if name in deprecated:
            new = deprecated[name]
            warnings.warn(f"{package}.{name} moved to {new}.{name}; the old name goes in dhmlite 0.3",
                          DeprecationWarning, stacklevel=2)  # fmt: skip
            return getattr(importlib.import_module(new), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__():
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__


#: dhmlite 0.1 module path -> its dhmlite 0.2 home.
MOVED_MODULES = {
    "dhmlite.hand": "dhmlite.rig.hand",
    "dhmlite.model.kinematics": "dhmlite.rig.kinematics",
    "dhmlite.synth.skinning": "dhmlite.rig.skinning",
    "dhmlite.model.pose": "dhmlite.pose.solver",
    "dhmlite.model.runtime": "dhmlite.runtime.fast",
    "dhmlite.model.export": "dhmlite.runtime.export",
    "dhmlite.model.evaluate": "dhmlite.evaluate.protocol",
    "dhmlite.model.experiments": "dhmlite.evaluate.experiments",
    "dhmlite.curate.metrics": "dhmlite.surface",
}


class _MovedModule(types.ModuleType):
    """Stands at an old module path; forwards every attribute to the new module."""

    def __init__(self, name: str, target: str):
        super().__init__(name, f"moved to {target}")
        self.__dict__["_target"] = target
        self.__dict__["_module"] = None

    def __getattr__(self, name: str):
        if name.startswith("__") and name.endswith("__"):
            raise AttributeError(name)
        warnings.warn(f"{self.__name__} moved to {self._target}; the old path goes in dhmlite 0.3",
                      DeprecationWarning, stacklevel=2)  # fmt: skip
        if self.__dict__["_module"] is None:
            self.__dict__["_module"] = importlib.import_module(self._target)
        return getattr(self.__dict__["_module"], name)

    def __dir__(self):
        return dir(importlib.import_module(self._target))


class _MovedFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, fullname, path=None, target=None):
        if fullname in MOVED_MODULES:
            return importlib.machinery.ModuleSpec(fullname, self)
        return None

    def create_module(self, spec):
        return _MovedModule(spec.name, MOVED_MODULES[spec.name])

    def exec_module(self, module):
        pass


def install_aliases() -> None:
    """Make the :data:`MOVED_MODULES` paths importable (idempotent)."""
    if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _MovedFinder())
