"""Renaming a public argument or moving a module without breaking its callers (docs/api-policy.md,
"Deprecations").

``@renamed_argument("old", "new", since="0.3", removed_in="0.4")`` on a function whose parameter
is now ``new``: a call with ``old=`` still works for one minor version and warns with a
:class:`DeprecationWarning` naming both; a call giving both is a :class:`TypeError`.

``moved_modules({"bidastereo.schedule": "bidastereo.inference.schedule"}, since="0.3",
removed_in="0.4")``, called once by the package: ``import bidastereo.schedule`` (or ``from
bidastereo.schedule import ...``) still works for one minor version, gives the module at its new
path and warns with a :class:`DeprecationWarning` naming both paths.
"""

from __future__ import annotations

import functools
import importlib
import importlib.abc
import importlib.machinery
import inspect
import sys
import typing
import warnings
from collections.abc import Callable, Mapping
from typing import TypeVar

Function = TypeVar("Function", bound=Callable[..., object])


def renamed_argument(old: str, new: str, *, since: str, removed_in: str) -> Callable[[Function], Function]:
    """Accept ``old`` as a deprecated keyword for the parameter ``new`` of the decorated function."""

    def decorate(function: Function) -> Function:
        signature = inspect.signature(function)
        if new not in signature.parameters:
            raise TypeError(f"{function.__qualname__} has no parameter {new!r} for {old!r} to be renamed to")
        if old in signature.parameters:
            raise TypeError(f"{function.__qualname__} still has a parameter {old!r}; it cannot be a deprecated name")
        name = function.__qualname__

        @functools.wraps(function)
        @typing.no_type_check  # no runtime checker's frame between the caller and the warning
        def wrapper(*args, **kwargs):
            if old in kwargs:
                if new in kwargs or new in signature.bind_partial(*args).arguments:
                    raise TypeError(
                        f"{name}() got both {old!r} and {new!r}; {old!r} is the name {new!r} had before "
                        f"bidastereo {since}: pass {new!r} only"
                    )
                warnings.warn(
                    f"{name}(): the argument {old!r} is now called {new!r} (since bidastereo {since}); "
                    f"{old!r} will stop working in {removed_in}",
                    DeprecationWarning,
                    stacklevel=2,
                )
                kwargs[new] = kwargs.pop(old)
            return function(*args, **kwargs)

        del wrapper.__no_type_check__  # keep the function's type hints visible (docs, checkers)
        renamed = dict(getattr(function, "__renamed_arguments__", {}))
        wrapper.__renamed_arguments__ = renamed | {old: (new, since, removed_in)}
        return typing.cast(Function, wrapper)

    return decorate


def moved_modules(moves: Mapping[str, str], *, since: str, removed_in: str) -> None:
    """Keep each old module path of ``moves`` (``{"bidastereo.schedule": "bidastereo.inference.schedule"}``)
    importable for one minor version: ``import old`` gives the module at its new path, the same object,
    and warns with a :class:`DeprecationWarning` naming both paths and the version that removes the old one."""
    moves = dict(moves)

    @typing.no_type_check  # no runtime checker's frame between the import statement and the warning
    class MovedModuleFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
        """Finds a moved module under its old name: the module at its new path, imported with a warning."""

        def find_spec(self, fullname, path, target=None):
            return importlib.machinery.ModuleSpec(fullname, self) if fullname in moves else None

        def create_module(self, spec):
            new = moves[spec.name]
            warnings.warn(
                f"the module {spec.name} is now {new} (since bidastereo {since}); "
                f"{spec.name} will stop working in {removed_in}",
                DeprecationWarning,
                stacklevel=2,  # the warnings module skips the import system's frames: the import statement
            )
            module = importlib.import_module(new)
            spec.loader_state = module.__spec__  # the import system gives the module the old name's spec next
            return module

        def exec_module(self, module) -> None:
            module.__spec__ = module.__spec__.loader_state  # the module's own spec back: nothing runs again

    sys.meta_path.append(MovedModuleFinder())
