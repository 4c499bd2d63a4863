"""Strict YAML -> frozen dataclass loading.

Config classes are plain frozen dataclasses defined next to the code they configure (`network/config.py`,
`graph/config.py`, ...), with a one-line docstring per field and range checks in `__post_init__` that raise
`ValueError`. This module reads a YAML file with the safe loader and builds such a class, refusing unknown keys,
wrong types and out-of-range values with a `HybridVioError` that names the file, the key and what is allowed.
YAML values only override the dataclass defaults.
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from hybrid_vio.errors import HybridVioError

T = TypeVar("T")
SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml's parser where PyYAML has it: the same
# documents and line marks, several times faster on the long synthetic configs


class _StrictLoader(SAFE_LOADER):
    """The safe loader, refusing a key written twice in one mapping (YAML would keep the last one silently).

    The check runs where the safe constructor flattens a mapping's '<<' merges, before they are spliced in (a merge
    may override: that is what it is for), once per mapping node: flattening rewrites a node in place, and an
    alias of it is flattened again."""

    def flatten_mapping(self, node):
        checked = self.__dict__.setdefault("_checked_nodes", set())
        if id(node) not in checked:
            checked.add(id(node))
            seen = set()
            for key_node, _ in node.value:
                # a merge key twice drops the first merge: several go in one list, <<: [*a, *b]
                key = "<<" if key_node.tag == "tag:yaml.org,2002:merge" else \
                    self.construct_object(key_node, deep=True)
                if not isinstance(key, typing.Hashable):
                    continue  # the constructor refuses it ("found unhashable key")
                if key in seen:
                    raise yaml.constructor.ConstructorError(None, None, f"key {key!r} is given twice",
                                                            key_node.start_mark)
                seen.add(key)
        super().flatten_mapping(node)


def load_yaml_mapping(path: str | Path) -> dict:
    """Read a YAML file whose top level is a mapping (OpenCV's `%YAML:1.0` header line is tolerated)."""
    path = Path(path)
    if not path.is_file():
        raise HybridVioError("file not found", path=path)
    from hybrid_vio.io_utils import text_lines
    text = "".join(text_lines(path))
    if text.startswith("%YAML:"):  # OpenCV/EuRoC files: PyYAML only knows '%YAML 1.x'
        text = text.split("\n", 1)[1] if "\n" in text else ""
    try:
        data = yaml.load(text, Loader=_StrictLoader)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        line = None if mark is None else mark.line + 1
        raise HybridVioError(f"not valid YAML ({getattr(err, 'problem', err)})", path=path, line=line) from None
    except (ValueError, TypeError) as err:  # a value its tag cannot be (a date 2020-13-45, !!int abc)
        raise HybridVioError(f"not valid YAML ({err})", path=path) from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise HybridVioError("the top level must be a mapping of keys to values", path=path)
    return data


def load_config(path: str | Path, cls: type[T]) -> T:
    """Load `path` into the frozen dataclass `cls` (nested dataclasses allowed)."""
    return from_dict(load_yaml_mapping(path), cls, source=str(path))


def from_dict(data: dict, cls: type[T], *, source: str = "<config>", prefix: str = "") -> T:
    """Build dataclass `cls` from a mapping; every error names `source` and the dotted key."""
    if not isinstance(data, dict):
        raise HybridVioError(f"expected a mapping for {cls.__name__}, got {type(data).__name__}",
                             path=source, key=prefix.rstrip(".") or None)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields), key=str)  # YAML keys need not be strings (1:, ~:)
    if unknown:
        raise HybridVioError(f"unknown key; allowed keys: {', '.join(sorted(fields))}",
                             path=source, key=prefix + str(unknown[0]))
    missing = [name for name, f in fields.items() if name not in data
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise HybridVioError("missing key (it has no default)", path=source, key=prefix + missing[0])
    hints = typing.get_type_hints(cls)
    kwargs = {name: _convert(value, hints[name], source, prefix + name) for name, value in data.items()}
    try:
        return cls(**kwargs)
    except HybridVioError as err:  # a check of the class itself: add the file and key it does not know
        if err.path is not None:
            raise
        raise HybridVioError(err.what, path=source, line=err.line, frame=err.frame,
                             key=err.key or prefix.rstrip(".") or None) from None
    except ValueError as err:
        raise HybridVioError(str(err), path=source, key=prefix.rstrip(".") or None) from None
    except TypeError as err:  # a required field is missing
        raise HybridVioError(str(err), path=source, key=prefix.rstrip(".") or None) from None


def _convert(value: Any, hint: Any, source: str, key: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if dataclasses.is_dataclass(hint):
        return from_dict(value, hint, source=source, prefix=key + ".")
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return _convert(value, arg, source, key)
            except HybridVioError as err:
                errors.append(err.what)
        raise HybridVioError("; ".join(errors), path=source, key=key)
    if origin is typing.Literal:
        if value not in args:
            raise HybridVioError(f"got {value!r}; allowed values: {', '.join(map(repr, args))}",
                                 path=source, key=key)
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise HybridVioError(f"expected a list, got {value!r}", path=source, key=key)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], source, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise HybridVioError(f"expected a list of {len(args)} values, got {len(value)}", path=source, key=key)
        return tuple(_convert(v, a, source, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise HybridVioError(f"expected a number, got {value!r}", path=source, key=key)
        if not finite_number(value):  # YAML's .nan / .inf: no setting of the project means either
            shown = repr(value) if len(repr(value)) <= 40 else f"a number of {len(str(abs(value)))} digits"
            raise HybridVioError(f"expected a finite number, got {shown}", path=source, key=key)
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise HybridVioError(f"expected a whole number, got {value!r}", path=source, key=key)
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise HybridVioError(f"expected true or false, got {value!r}", path=source, key=key)
        return value
    if hint is str:
        if not isinstance(value, str):
            raise HybridVioError(f"expected a string, got {value!r}", path=source, key=key)
        return value
    raise HybridVioError(f"config field type {hint!r} is not supported by the loader", path=source, key=key)


def finite_number(value: int | float) -> bool:
    """math.isfinite, False for a whole number past float's range (YAML reads 1e400 written out as an int)."""
    try:
        return math.isfinite(value)
    except OverflowError:  # a whole number past float's range
        return False


def to_dict(config: Any) -> dict:
    """A dataclass config as plain YAML-able Python values (tuples become lists)."""
    def plain(value):
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value
    return plain(dataclasses.asdict(config))
