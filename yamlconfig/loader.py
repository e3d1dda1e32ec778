"""Strict loading of YAML files into (nested) dataclasses, with `file:line: field: problem` errors.

Config files are edited by hand on the recording machine, often by people who did not write them, so
every mistake is reported as ONE line naming the file, the line and the field (never a traceback),
and nothing is silently ignored: unknown keys, duplicate keys and wrong types are all errors.

Supported field types: str, int (not bool), float (int accepted), bool, pathlib.Path, Literal[...],
X | None, list[T], tuple[T, ...], tuple[A, B, ...], dict[K, T], nested dataclasses, and unions of
dataclasses told apart by a `kind: Literal[...]` field. Fields with defaults are optional. A float
is always finite: `.nan`, `.inf` and numbers beyond the float range are refused, since no setting
means them and they crash far from the file (NaN to int, overflow).

After conversion, each dataclass instance built from the file that defines `validate(self)` has it
called (innermost first); it may raise :class:`ConfigValueError` naming a field path relative to
itself (e.g. ``"devices[2].fps"``), which is reported at that field's line.
"""
from __future__ import annotations

import dataclasses
import math
import os
import re
import types
import typing
from pathlib import Path
from typing import Any, Literal, NoReturn, TypeVar, Union

import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from yamlconfig.errors import ConfigError, ConfigValueError, one_line

__all__ = ["field_line", "load_yaml_dataclass"]

T = TypeVar("T")

_MAP_TAG = "tag:yaml.org,2002:map"
_SEQ_TAG = "tag:yaml.org,2002:seq"
_MERGE_TAG = "tag:yaml.org,2002:merge"
_NULL_TAG = "tag:yaml.org,2002:null"
_DISCRIMINATOR = "kind"
# One step of a field path: `name`, `[3]` or `['odd key']`.
_PATH_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]|\['([^']*)'\]")


class _Fail(Exception):
    """Internal: a problem at a line; the loader adds the file name."""

    def __init__(self, line: int, field: str, problem: str) -> None:
        self.line, self.field, self.problem = line, field, problem


def load_yaml_dataclass(cls: type[T], path: str | os.PathLike[str]) -> T:
    """Read `path` and build a `cls` from it, or raise ConfigError for the first problem found."""
    file = os.fspath(path)
    try:
        text = Path(file).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(file, None, None, "no such file") from None
    except UnicodeDecodeError as e:
        raise ConfigError(file, None, None, f"not UTF-8 text ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise ConfigError(file, None, None, f"cannot read: {e.strerror or e}") from None

    loader = yaml.SafeLoader(text)
    try:
        try:
            root = loader.get_single_node()
        except yaml.MarkedYAMLError as e:
            mark = e.problem_mark or e.context_mark
            line = mark.line + 1 if mark else 1
            what = e.problem or e.context or "invalid YAML"
            if e.problem and e.context:  # e.g. "(while parsing a flow sequence started at line 7)"
                started = f" started at line {e.context_mark.line + 1}" if e.context_mark else ""
                what += f" ({e.context}{started})"
            raise ConfigError(file, line, None, f"YAML syntax error: {what}") from None
        except yaml.YAMLError as e:
            raise ConfigError(file, None, None, f"YAML error: {e}") from None
        if root is None:
            raise ConfigError(file, 1, None, "empty file (expected a mapping of settings)")
        if not isinstance(root, MappingNode):
            raise ConfigError(file, _line(root), None,
                              f"top level must be a mapping of settings, got {_describe(loader, root)}")
        converter = _Converter(loader)
        try:
            result = converter.convert(cls, root, "")
            converter.run_validators()
        except _Fail as f:
            raise ConfigError(file, f.line, f.field, f.problem) from None
        return typing.cast(T, result)
    finally:
        loader.dispose()


def field_line(path: str | os.PathLike[str], field_path: str) -> int | None:
    """The line where `field_path` (e.g. ``"recorder.control_socket"``) is written in the YAML file.

    None when the file does not write it (the field keeps its default) or no longer parses. For
    checks made after loading (e.g. on resolved paths) that still want to point at a line.
    """
    try:
        text = Path(os.fspath(path)).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return None
    loader = yaml.SafeLoader(text)
    try:
        root = loader.get_single_node()
        if not isinstance(root, MappingNode):
            return None
        node, exact = _Converter(loader).find(root, field_path)
        return _line(node) if exact else None
    except (yaml.YAMLError, _Fail):
        return None
    finally:
        loader.dispose()


def _line(node: Node) -> int:
    return node.start_mark.line + 1


def _source(node: ScalarNode) -> str:
    """The scalar as written in the file (`.nan`, `0640`), shortened for one-line messages."""
    text = node.value
    return text if len(text) <= 60 else text[:57] + "..."


def _scalar_value(loader: yaml.SafeLoader, node: ScalarNode) -> Any:
    return loader.construct_object(node, deep=True)


def _show(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value)


def _describe(loader: yaml.SafeLoader, node: Node) -> str:
    """What the file holds at `node`, for 'expected X, got Y' messages."""
    if isinstance(node, MappingNode):
        return "a mapping"
    if isinstance(node, SequenceNode):
        return "a list"
    try:
        shown = _show(_scalar_value(loader, typing.cast(ScalarNode, node)))
    except (yaml.YAMLError, ValueError):
        shown = repr(node.value)
    return shown if len(shown) <= 60 else shown[:57] + "..."


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _expected(tp: Any) -> str:
    """A human name for a type, for 'expected X' messages."""
    origin = typing.get_origin(tp)
    if tp is str:
        return "a string"
    if tp is bool:
        return "a boolean (true or false)"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is Path:
        return "a path"
    if tp is type(None):
        return "null"
    if origin is Literal:
        return "one of " + ", ".join(_show(a) for a in typing.get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_expected(a) for a in typing.get_args(tp))
    if origin is list:
        return "a list"
    if origin is tuple:
        args = typing.get_args(tp)
        return "a list" if len(args) == 2 and args[1] is Ellipsis else f"a list of {len(args)} items"
    if origin is dict or _is_dataclass_type(tp):
        return "a mapping"
    return getattr(tp, "__name__", str(tp))


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def _key_path(path: str, key: Any) -> str:
    # Dict keys that read like identifiers keep the dotted form; others are quoted.
    if isinstance(key, str) and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key):
        return _join(path, key)
    return f"{path}[{key!r}]"


class _Converter:
    def __init__(self, loader: yaml.SafeLoader) -> None:
        self.loader = loader
        # Every dataclass instance built from the file, innermost first (construction order).
        self.built: list[tuple[Any, MappingNode, str]] = []

    # -- structure -------------------------------------------------------------------------------

    def convert(self, tp: Any, node: Node, path: str) -> Any:
        origin = typing.get_origin(tp)
        if _is_dataclass_type(tp):
            return self._dataclass(tp, node, path)
        if origin in (Union, types.UnionType):
            return self._union(tp, node, path)
        if origin is Literal:
            return self._literal(tp, node, path)
        if origin is list:
            (item_tp,) = typing.get_args(tp)
            items = self._sequence(tp, node, path)
            return [self.convert(item_tp, n, f"{path}[{i}]") for i, n in enumerate(items)]
        if origin is tuple:
            return self._tuple(tp, node, path)
        if origin is dict:
            return self._dict(tp, node, path)
        if tp in (str, int, float, bool, Path, type(None)):
            return self._scalar(tp, node, path)
        raise TypeError(f"{path or 'config'}: unsupported field type {tp!r}")  # a programming error

    def _fail(self, node: Node, path: str, problem: str) -> NoReturn:
        raise _Fail(_line(node), path, problem)

    def _wrong(self, tp: Any, node: Node, path: str) -> NoReturn:
        self._fail(node, path, f"expected {_expected(tp)}, got {_describe(self.loader, node)}")

    def _construct(self, node: Node, path: str) -> Any:
        """The Python value of a scalar node (None for collections), as yaml.safe_load gives it."""
        if not isinstance(node, ScalarNode):
            return None
        try:
            return _scalar_value(self.loader, node)
        except (yaml.YAMLError, ValueError) as e:  # e.g. an impossible date, an unknown !tag
            self._fail(node, path, one_line(getattr(e, "problem", None) or str(e)))

    def _scalar(self, tp: Any, node: Node, path: str) -> Any:
        if not isinstance(node, ScalarNode):
            self._wrong(tp, node, path)
        value = self._construct(node, path)
        if tp is type(None):
            ok = value is None
        elif tp is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if ok:
                try:
                    value = float(value)
                except OverflowError:  # an int beyond the float range
                    value = math.inf
                if not math.isfinite(value):
                    self._fail(node, path, f"must be a finite number, got {_source(node)}")
        elif tp is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif tp is Path:
            ok = isinstance(value, str) and value != ""
            value = Path(value) if ok else value
        else:
            ok = type(value) is tp  # str or bool; exact, so a number is no string
        if not ok:
            shown = _describe(self.loader, node)
            if tp is str and node.value != shown:  # YAML 1.1 reads 0640 as 416, yes as true
                self._fail(node, path, f"expected a string, got {shown} (YAML reads {_source(node)} as "
                                       f"{shown}; put it in quotes: \"{_source(node)}\")")
            self._wrong(tp, node, path)
        return value

    def _literal(self, tp: Any, node: Node, path: str) -> Any:
        allowed = typing.get_args(tp)
        value = self._construct(node, path)
        # Compare types too, so that true is not taken for 1, nor 1.0 for 1.
        if isinstance(node, ScalarNode) and any(type(value) is type(a) and value == a for a in allowed):
            return value
        self._wrong(tp, node, path)

    def _union(self, tp: Any, node: Node, path: str) -> Any:
        members = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(members) < len(typing.get_args(tp)) and isinstance(node, ScalarNode) \
                and node.tag == _NULL_TAG:
            return None
        if len(members) == 1:
            return self.convert(members[0], node, path)
        if all(_is_dataclass_type(m) for m in members):
            return self._tagged(members, node, path)
        for member in members:  # plain unions such as int | str: the first that fits
            try:
                return self.convert(member, node, path)
            except _Fail:
                continue
        self._wrong(tp, node, path)

    def _tagged(self, members: list[type], node: Node, path: str) -> Any:
        by_kind: dict[Any, type] = {}
        for member in members:
            kind_tp = typing.get_type_hints(member).get(_DISCRIMINATOR)
            if typing.get_origin(kind_tp) is not Literal:
                raise TypeError(f"{member.__name__} needs a `{_DISCRIMINATOR}: Literal[...]` field")
            for value in typing.get_args(kind_tp):
                by_kind[value] = member
        known = ", ".join(str(k) for k in by_kind)
        pairs = self._mapping(node, path, f"a mapping with a '{_DISCRIMINATOR}' ({known})")
        if _DISCRIMINATOR not in pairs:
            self._fail(node, _join(path, _DISCRIMINATOR), f"missing required field (one of: {known})")
        kind_node = pairs[_DISCRIMINATOR][1]
        kind = self._construct(kind_node, _join(path, _DISCRIMINATOR))
        if not isinstance(kind_node, ScalarNode) or isinstance(kind, bool) or kind not in by_kind:
            self._fail(kind_node, _join(path, _DISCRIMINATOR),
                       f"unknown kind {_describe(self.loader, kind_node)} (known: {known})")
        return self._dataclass(by_kind[kind], node, path)

    def _sequence(self, tp: Any, node: Node, path: str) -> list[Node]:
        if not isinstance(node, SequenceNode):
            self._wrong(tp, node, path)
        if node.tag != _SEQ_TAG:
            self._fail(node, path, f"unsupported YAML tag {node.tag}")
        return list(node.value)

    def _tuple(self, tp: Any, node: Node, path: str) -> tuple[Any, ...]:
        args = typing.get_args(tp)
        items = self._sequence(tp, node, path)
        if len(args) == 2 and args[1] is Ellipsis:
            item_types = [args[0]] * len(items)
        else:
            if len(items) != len(args):
                self._fail(node, path, f"expected a list of {len(args)} items, got {len(items)}")
            item_types = list(args)
        return tuple(self.convert(t, n, f"{path}[{i}]") for i, (t, n) in enumerate(zip(item_types, items)))

    def _dict(self, tp: Any, node: Node, path: str) -> dict[Any, Any]:
        key_tp, value_tp = typing.get_args(tp)
        out: dict[Any, Any] = {}
        for key_node, value_node in self._mapping(node, path, "a mapping").values():
            try:
                key = self.convert(key_tp, key_node, path)
            except _Fail as f:
                self._fail(key_node, path, f"bad key: {f.problem} (quote keys that are not text)")
            out[key] = self.convert(value_tp, value_node, _key_path(path, key))
        return out

    def _mapping(self, node: Node, path: str, expected: str) -> dict[Any, tuple[Node, Node]]:
        """The mapping's entries by key, in file order, merge keys (<<) applied, duplicates refused."""
        if not isinstance(node, MappingNode):
            self._fail(node, path, f"expected {expected}, got {_describe(self.loader, node)}")
        pairs: dict[Any, tuple[Node, Node]] = {}
        for key_node, value_node in self._merged_pairs(node, path):
            if not isinstance(key_node, ScalarNode):
                self._fail(key_node, path, "mapping keys must be plain values, not lists or mappings")
            key = self._construct(key_node, path)
            pairs.pop(key, None)  # re-insert so that the entry that wins keeps its file position
            pairs[key] = (key_node, value_node)
        return pairs

    def _merged_pairs(self, node: MappingNode, path: str) -> list[tuple[Node, Node]]:
        # Non-mutating version of YAML's merge keys: merged entries first, own entries win.
        if node.tag != _MAP_TAG:
            self._fail(node, path, f"unsupported YAML tag {node.tag}")
        merged: list[tuple[Node, Node]] = []
        own: list[tuple[Node, Node]] = []
        seen: dict[Any, int] = {}
        for key_node, value_node in node.value:
            if key_node.tag == _MERGE_TAG:
                sources = value_node.value if isinstance(value_node, SequenceNode) else [value_node]
                for source in reversed(sources):  # earlier sources win, as in YAML
                    if not isinstance(source, MappingNode):
                        self._fail(source, path, "'<<' must merge a mapping or a list of mappings")
                    merged.extend(self._merged_pairs(source, path))
                continue
            if isinstance(key_node, ScalarNode):
                key = self._construct(key_node, path)
                if key in seen:
                    self._fail(key_node, _key_path(path, key),
                               f"duplicate key (first at line {seen[key]})")
                seen[key] = _line(key_node)
            own.append((key_node, value_node))
        return merged + own

    def _dataclass(self, cls: type, node: Node, path: str) -> Any:
        pairs = self._mapping(node, path, "a mapping")
        fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
        hints = typing.get_type_hints(cls)
        kwargs: dict[str, Any] = {}
        for key, (key_node, value_node) in pairs.items():
            if key not in fields:
                self._fail(key_node, _key_path(path, key), f"unknown key (known: {', '.join(fields)})")
            kwargs[key] = self.convert(hints[key], value_node, _join(path, key))
        for name, f in fields.items():
            required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            if required and name not in kwargs:
                self._fail(node, _join(path, name), "missing required field")
        try:
            instance = cls(**kwargs)
        except ConfigValueError as e:  # raised by a __post_init__
            self._fail(self._locate(typing.cast(MappingNode, node), e.field), _join(path, e.field),
                       e.message)
        except (TypeError, ValueError) as e:
            self._fail(node, path, one_line(str(e)))
        self.built.append((instance, typing.cast(MappingNode, node), path))
        return instance

    # -- validation ------------------------------------------------------------------------------

    def run_validators(self) -> None:
        for instance, node, path in self.built:
            validate = getattr(instance, "validate", None)
            if not callable(validate):
                continue
            try:
                validate()
            except ConfigValueError as e:
                self._fail(self._locate(node, e.field), _join(path, e.field), e.message)

    def _locate(self, node: MappingNode, field_path: str) -> Node:
        """The node where `field_path` (e.g. 'devices[2].fps') is written, or its nearest ancestor.

        A field points at its key (so a block mapping or list points at its `name:` line); a field
        left to its default points at the mapping that would hold it.
        """
        return self.find(node, field_path)[0]

    def find(self, node: MappingNode, field_path: str) -> tuple[Node, bool]:
        """:meth:`_locate`'s node, and whether it is the field itself (False: an ancestor)."""
        here: Node = node
        best: Node = node
        for name, index, quoted in _PATH_STEP.findall(field_path):
            name = name or quoted
            if name:
                if not isinstance(here, MappingNode):
                    return best, False
                entry = self._mapping(here, "", "a mapping").get(name)
                if entry is None:
                    return best, False
                best, here = entry
            else:
                if not (isinstance(here, SequenceNode) and int(index) < len(here.value)):
                    return best, False
                best = here = here.value[int(index)]
        return best, True
