"""The public API of bidastereo as data, the checked-in snapshot of it, and how the two differ.

What is public (docs/api-policy.md): the package ``bidastereo`` and each of its modules and
subpackages one level down whose name has no leading underscore, except ``INTERNAL_MODULES`` and
the ``LAYER_FOLDERS``, whose modules are recorded under the paths they had before they moved there
(``bidastereo._MOVED_MODULES``: those paths keep working, deprecated, until 0.4);
in each of them, the names in ``__all__`` or, in a module without one, the names it defines (not
imports) without a leading underscore. Recorded for each name: functions with their parameters
(name, kind, default, annotation) and return annotation; classes with their bases, constructor,
dataclass fields and public members (methods, properties, class attributes); constants with
their type and value; type aliases with their meaning. A name exported by several public
modules is recorded once, where it is defined, and as an alias elsewhere.

Regenerate ``tests/api_snapshot.json`` after a deliberate API change (with a CHANGELOG entry)::

    python tests/api_snapshot.py --write
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib
import inspect
import json
import logging
import pkgutil
import re
import sys
import types
import typing
import warnings
from collections.abc import Mapping
from pathlib import Path

import jaxtyping

SNAPSHOT = Path(__file__).with_name("api_snapshot.json")
REGENERATE = "python tests/api_snapshot.py --write"

#: Modules one level down that are not public, and why.
INTERNAL_MODULES = {
    "arrays": "the checks of arrays handed in, public as bidastereo.io's writers take them",
    "atomic": "atomic writes for every layer, public as bidastereo.io.AtomicFile and remove_stale_temporaries",
    "__main__": "runs the command line",
    "cli": "the command line's interface is its options (docs/cli.md), not its Python functions",
    "evaluation": "the command line's evaluate",
    "inputs": "the checks behind predict and stream",
    "outputs": "the command line's output folders",
    "pretrained": "package data (the shipped checkpoint)",
    "streaming": "the engine behind predict and stream",
}

#: Folders of the package's layers (docs/README.md, "Layout") that hold modules and export nothing
#: themselves. Until 0.4 their modules are public under their old paths, one level down
#: (``bidastereo._MOVED_MODULES``). ``export`` and ``training`` are layers and public modules: they
#: export the names of their graph and their loop.
LAYER_FOLDERS = ("apps", "geometry", "inference")
#: Where the names of a module that is not one level down are documented, besides the moved ones.
REEXPORTED_MODULES = {
    "bidastereo.atomic": "bidastereo.io", "bidastereo.arrays": "bidastereo.io",
    "bidastereo.inference.plan": "bidastereo.model",
    "bidastereo.export.graph": "bidastereo.export", "bidastereo.training.loop": "bidastereo.training",
    "bidastereo.training.recipes": "bidastereo.training", "bidastereo.apps.job_spec": "bidastereo.jobs",
    "bidastereo.apps.preparation": "bidastereo.jobs", "bidastereo.apps.segments": "bidastereo.jobs",
    "bidastereo.apps.motion_states": "bidastereo.jobs",
}

#: Dunder methods that are part of a class's interface.
PUBLIC_DUNDERS = frozenset({"__call__", "__iter__", "__len__", "__getitem__", "__contains__", "__enter__", "__exit__"})

_KINDS = {
    inspect.Parameter.POSITIONAL_ONLY: "positional-only",
    inspect.Parameter.POSITIONAL_OR_KEYWORD: "positional or keyword",
    inspect.Parameter.VAR_POSITIONAL: "*args",
    inspect.Parameter.KEYWORD_ONLY: "keyword-only",
    inspect.Parameter.VAR_KEYWORD: "**kwargs",
}
_SIMPLE = (str, int, float, bool, type(None))


def public_module_names() -> list[str]:
    """``bidastereo`` and its public modules, as they are installed now (moved ones at their old paths)."""
    import bidastereo

    names = [info.name for info in pkgutil.iter_modules(bidastereo.__path__) if info.name not in LAYER_FOLDERS]
    names += [old.removeprefix("bidastereo.") for old in bidastereo._MOVED_MODULES]
    found = [f"bidastereo.{name}" for name in names if not name.startswith("_") and name not in INTERNAL_MODULES]
    return ["bidastereo", *sorted(found)]


def import_public_modules() -> dict[str, types.ModuleType]:
    """The public modules by name, imported; a moved module's old path without its DeprecationWarning."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "the module bidastereo", DeprecationWarning)
        return {name: importlib.import_module(name) for name in public_module_names()}


def documented_module(name: str) -> str:
    """The module path that names defined in module ``name`` are recorded under."""
    import bidastereo

    old_paths = {new: old for old, new in bidastereo._MOVED_MODULES.items()} | REEXPORTED_MODULES
    return old_paths.get(name, name)


def defined_names(module: types.ModuleType) -> list[str]:
    """Top-level names the module's source defines (functions, classes, assignments), in order."""
    tree = ast.parse(Path(module.__file__).read_text(encoding="utf-8"))
    names = []
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.append(node.name)
        elif isinstance(node, ast.Assign):
            names += [target.id for target in node.targets if isinstance(target, ast.Name)]
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.append(node.target.id)
    return list(dict.fromkeys(names))


def public_names(module: types.ModuleType) -> list[str]:
    """``__all__``, or the defined names without a leading underscore (loggers and modules left out)."""
    if hasattr(module, "__all__"):
        return sorted(module.__all__)
    return sorted(
        name
        for name in defined_names(module)
        if not name.startswith("_")
        and not isinstance(getattr(module, name), (logging.Logger, types.ModuleType, typing.TypeVar))
    )


def type_text(annotation: object) -> str:
    """An annotation or alias as text, the same on every Python version (strings are kept)."""
    if isinstance(annotation, str):
        return annotation
    if isinstance(annotation, typing.ForwardRef):
        return annotation.__forward_arg__
    if annotation is type(None) or annotation is None:
        return "None"
    if isinstance(annotation, type) and issubclass(annotation, jaxtyping.AbstractArray):
        return annotation.__name__  # e.g. Float32[Tensor, 'frames 3 height width']
    if isinstance(annotation, list):
        return "[" + ", ".join(type_text(item) for item in annotation) + "]"
    origin, arguments = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        return " | ".join(type_text(argument) for argument in arguments)
    if origin is typing.Literal:
        return "Literal[" + ", ".join(repr(argument) for argument in arguments) + "]"
    if origin is not None:
        return f"{type_text(origin)}[{', '.join(type_text(argument) for argument in arguments)}]"
    if isinstance(annotation, type):
        if annotation.__module__ == "builtins":
            return annotation.__qualname__
        return f"{documented_module(annotation.__module__)}.{annotation.__qualname__}"
    return repr(annotation)


def value_text(value: object) -> str:
    """A default or constant as text, without memory addresses."""
    return re.sub(r" at 0x[0-9a-fA-F]+", "", repr(value))


def parameters(function: object) -> list[dict[str, str]]:
    described = []
    for parameter in inspect.signature(function).parameters.values():
        entry = {"name": parameter.name, "kind": _KINDS[parameter.kind]}
        if parameter.default is not inspect.Parameter.empty:
            entry["default"] = value_text(parameter.default)
        if parameter.annotation is not inspect.Parameter.empty:
            entry["annotation"] = type_text(parameter.annotation)
        described.append(entry)
    return described


def describe_function(function: object, kind: str = "function") -> dict[str, object]:
    entry: dict[str, object] = {"kind": kind, "parameters": parameters(function)}
    returns = inspect.signature(function).return_annotation
    if returns is not inspect.Signature.empty:
        entry["returns"] = type_text(returns)
    renamed = getattr(function, "__renamed_arguments__", None)
    if renamed:
        entry["deprecated_arguments"] = {old: {"new": new, "since": since, "removed_in": removed} for old, (new, since, removed) in sorted(renamed.items())}
    return entry


def describe_constant(value: object) -> dict[str, object]:
    if isinstance(value, _SIMPLE) or (isinstance(value, (tuple, frozenset)) and all(isinstance(item, _SIMPLE) for item in value)):
        shown = sorted(value) if isinstance(value, frozenset) else value
        return {"kind": "constant", "type": type(value).__name__, "value": value_text(shown)}
    if isinstance(value, Mapping):
        return {"kind": "constant", "type": type(value).__name__, "keys": sorted(map(str, value))}
    return {"kind": "constant", "type": type_text(type(value))}


def is_type_alias(value: object) -> bool:
    return (isinstance(value, type) and issubclass(value, jaxtyping.AbstractArray)) or typing.get_origin(value) is not None


def class_members(cls: type, key: str) -> dict[str, dict[str, object]]:
    """The class's own public members (inherited ones are recorded on the class defining them)."""
    fields = {field.name for field in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else set()
    members = {}
    for name, member in sorted(vars(cls).items()):
        if (name.startswith("_") and name not in PUBLIC_DUNDERS) or name in fields:
            continue
        if isinstance(member, staticmethod):
            members[f"{key}.{name}"] = describe_function(member.__func__, "staticmethod")
        elif isinstance(member, classmethod):
            members[f"{key}.{name}"] = describe_function(member.__func__, "classmethod")
        elif isinstance(member, property):
            entry = {"kind": "property"}
            returns = inspect.signature(member.fget).return_annotation
            if returns is not inspect.Signature.empty:
                entry["returns"] = type_text(returns)
            members[f"{key}.{name}"] = entry
        elif inspect.isfunction(member):
            members[f"{key}.{name}"] = describe_function(member, "method")
        else:
            members[f"{key}.{name}"] = describe_constant(member) | {"kind": "class attribute"}
    return members


def describe_class(cls: type, key: str) -> dict[str, dict[str, object]]:
    kind = "exception" if issubclass(cls, BaseException) else "dataclass" if dataclasses.is_dataclass(cls) else "class"
    entry: dict[str, object] = {"kind": kind, "bases": [type_text(base) for base in cls.__bases__]}
    if dataclasses.is_dataclass(cls):
        entry["fields"] = [
            {"name": field.name, "type": type_text(field.type), "init": field.init}
            | ({"default": value_text(field.default)} if field.default is not dataclasses.MISSING else {})
            | ({"default": "<factory>"} if field.default_factory is not dataclasses.MISSING else {})
            for field in dataclasses.fields(cls)
        ]
    elif not issubclass(cls, BaseException):
        entry["parameters"] = parameters(cls)
    return {key: entry, **class_members(cls, key)}


def canonical_keys(modules: dict[str, types.ModuleType]) -> dict[int, str]:
    """For each class, function or mapping exported more than once: the key it is recorded under.

    That is the exporting module nearest to where the object is defined (the longest module name
    that prefixes its ``__module__``), or for a mapping the module whose source assigns it.
    """
    exporters: dict[int, list[tuple[str, str]]] = {}
    for module_name, module in modules.items():
        for name in public_names(module):
            value = getattr(module, name)
            if inspect.isclass(value) or inspect.isfunction(value) or isinstance(value, dict):
                exporters.setdefault(id(value), []).append((module_name, name))
    chosen = {}
    for identity, places in exporters.items():
        if len(places) == 1:
            continue
        value = getattr(modules[places[0][0]], places[0][1])
        home = getattr(value, "__module__", None) if not isinstance(value, dict) else None
        if home is not None:
            home = documented_module(home)
            candidates = [place for place in places if home == place[0] or home.startswith(place[0] + ".")]
        else:
            candidates = [place for place in places if place[1] in defined_names(modules[place[0]])]
        module_name, name = max(candidates or places, key=lambda place: (len(place[0]), place))
        chosen[identity] = f"{module_name}.{name}"
    return chosen


def snapshot() -> dict[str, object]:
    """The live public API: ``{"modules": [...], "api": {key: description}}``.

    A public module that fails to import raises here: the snapshot, and the test, fail with it.
    """
    modules = import_public_modules()
    canonical = canonical_keys(modules)
    api: dict[str, dict[str, object]] = {}
    for module_name, module in modules.items():
        for name in public_names(module):
            key, value = f"{module_name}.{name}", getattr(module, name)
            home = canonical.get(id(value), key)
            if home != key:
                api[key] = {"kind": "alias", "of": home}
            elif is_type_alias(value):
                api[key] = {"kind": "type alias", "value": type_text(value)}
            elif inspect.isclass(value):
                api |= describe_class(value, key)
            elif inspect.isfunction(value):
                api[key] = describe_function(value)
            else:
                api[key] = describe_constant(value)
    return {"modules": list(modules), "api": dict(sorted(api.items()))}


def _parameter_text(parameter: dict[str, str]) -> str:
    details = [parameter["kind"]]
    if "default" in parameter:
        details.append(f"default {parameter['default']}")
    if "annotation" in parameter:
        details.append(f"annotation {parameter['annotation']}")
    return ", ".join(details)


def _listed_differences(key: str, what: str, expected: list[dict], actual: list[dict]) -> list[str]:
    """Differences of two lists of named items (parameters, fields), by name and then by order."""
    before = {item["name"]: item for item in expected}
    after = {item["name"]: item for item in actual}
    found = [f"{key}: {what} {name!r} removed (was {_parameter_text(before[name]) if what == 'parameter' else before[name]})" for name in before if name not in after]
    found += [f"{key}: {what} {name!r} added ({_parameter_text(after[name]) if what == 'parameter' else after[name]})" for name in after if name not in before]
    for name in before.keys() & after.keys():
        for attribute in sorted(before[name].keys() | after[name].keys()):
            if attribute != "name" and before[name].get(attribute) != after[name].get(attribute):
                found.append(
                    f"{key}: {what} {name!r} {attribute} changed from {before[name].get(attribute, '(none)')} "
                    f"to {after[name].get(attribute, '(none)')}"
                )
    kept_before = [name for name in before if name in after]
    kept_after = [name for name in after if name in before]
    if kept_before != kept_after:
        found.append(f"{key}: {what} order changed from ({', '.join(kept_before)}) to ({', '.join(kept_after)})")
    return sorted(found)


def differences(expected: dict[str, object], actual: dict[str, object]) -> list[str]:
    """What changed from the ``expected`` snapshot to the ``actual`` API, one line per change."""
    found = [f"public module {name} removed" for name in expected["modules"] if name not in actual["modules"]]
    found += [f"public module {name} added" for name in actual["modules"] if name not in expected["modules"]]
    before, after = expected["api"], actual["api"]
    found += [f"{key}: removed (was a {before[key]['kind']})" for key in before if key not in after]
    found += [f"{key}: added (a {after[key]['kind']})" for key in after if key not in before]
    for key in sorted(before.keys() & after.keys()):
        old, new = before[key], after[key]
        for attribute in sorted(old.keys() | new.keys()):
            if old.get(attribute) == new.get(attribute):
                continue
            if attribute in ("parameters", "fields") and attribute in old and attribute in new:
                found += _listed_differences(key, attribute[:-1], old[attribute], new[attribute])
            else:
                found.append(f"{key}: {attribute} changed from {old.get(attribute, '(none)')} to {new.get(attribute, '(none)')}")
    return found


def check(path: Path = SNAPSHOT, live: dict[str, object] | None = None) -> None:
    """Raise ``AssertionError`` listing every difference between the snapshot at ``path`` and the API."""
    found = differences(json.loads(path.read_text(encoding="utf-8")), snapshot() if live is None else live)
    if found:
        raise AssertionError(
            f"the public API differs from {path.name}:\n  " + "\n  ".join(found) + "\n"
            f"If the change is deliberate, regenerate the snapshot with `{REGENERATE}` and add a CHANGELOG "
            "entry (docs/api-policy.md, 'Changing the API'); a renamed argument keeps its old name for a minor "
            "version with bidastereo._deprecation.renamed_argument."
        )


def write(path: Path = SNAPSHOT) -> None:
    path.write_text(json.dumps(snapshot(), indent=1) + "\n", encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help=f"rewrite {SNAPSHOT.name} from the installed package")
    arguments = parser.parse_args(argv)
    if arguments.write:
        write()
        print(f"wrote {SNAPSHOT}")
        return 0
    try:
        check()
    except AssertionError as error:
        print(error, file=sys.stderr)
        return 1
    print(f"the public API matches {SNAPSHOT.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
