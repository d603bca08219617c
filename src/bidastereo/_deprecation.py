"""Renaming a public argument without breaking its callers (docs/api-policy.md, "Deprecations").

``@renamed_argument("old", "new", since="0.3", removed_in="0.4")`` on a function whose parameter
is now ``new``: a call with ``old=`` still works for one minor version and warns with a
:class:`DeprecationWarning` naming both; a call giving both is a :class:`TypeError`.
"""

from __future__ import annotations

import functools
import inspect
import typing
import warnings
from collections.abc import Callable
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
