"""Study variants for tests: the default study with overrides, each of which must name a field.

A string replace on the study text that stops matching is a silent no-op; an override here that
names no field of the default study raises `UnknownStudyKey`, and the result is checked by
`protocol.study.parse_study` unless a test asks for a broken study on purpose (`check=False`).

Overrides are dotted paths into the parsed TOML data, applied in order: a list index is a number,
`*` is every element (`"tasks.*.max_duration_s": 30.0`), `DELETE` removes a key, and `New(value)`
adds a key the default does not have (for a test of a study with an unknown field). Keyword
arguments are nested overrides of top-level keys, merged key by key (`pauses={"before_s": 0.5}`).
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from protocol.study import Study, default_study_text, parse_study

DELETE = object()  # an override value that removes the key


@dataclass(frozen=True)
class New:
    """An override value for a key that the default study does not have (and must not have)."""

    value: Any


class UnknownStudyKey(KeyError):
    """An override names a key (or list index) that the default study does not have."""

    def __init__(self, path: str, missing: str):
        super().__init__(f"{path!r}: the study has no {missing!r} there")


class KnownStudyKey(KeyError):
    """A `New` override names a key that the default study already has."""

    def __init__(self, path: str):
        super().__init__(f"{path!r}: the study has this key already; override it without New")


def default_study_data() -> dict[str, Any]:
    """The default study as TOML data (a fresh copy, for a test to take pieces from)."""
    return tomllib.loads(default_study_text())


def study_data(overrides: Mapping[str, Any] | None = None, /, **nested: Any) -> dict[str, Any]:
    """The default study's data with `overrides` (dotted paths) and `nested` applied."""
    data = default_study_data()
    for key, value in nested.items():
        _merge(data, key, value, key)
    for path, value in (overrides or {}).items():
        _set(data, path.split("."), value, path)
    return data


def study_toml(
    overrides: Mapping[str, Any] | None = None, /, *, check: bool = True, **nested: Any
) -> str:
    """The TOML text of a study variant; `check=False` for a study meant to be invalid."""
    text = dumps(study_data(overrides, **nested))
    if check:
        parse_study(text, source="tests.studies")
    return text


def make_study(overrides: Mapping[str, Any] | None = None, /, **nested: Any) -> Study:
    """The parsed study of a variant."""
    return parse_study(study_toml(overrides, check=False, **nested), source="tests.studies")


# ------------------------------------------------------------------------------------ overrides


def _merge(container: dict[str, Any], key: str, value: Any, path: str) -> None:
    if isinstance(value, New):
        _add(container, key, value, path)
    elif key not in container:
        raise UnknownStudyKey(path, key)
    elif value is DELETE:
        del container[key]
    elif isinstance(value, Mapping) and isinstance(container[key], dict):
        for sub, subvalue in value.items():
            _merge(container[key], sub, subvalue, f"{path}.{sub}")
    else:
        container[key] = copy.deepcopy(value)


def _set(node: Any, parts: list[str], value: Any, path: str) -> None:
    head, rest = parts[0], parts[1:]
    if isinstance(node, list):
        if head == "*":
            targets = list(range(len(node)))
        elif head.isdigit() and int(head) < len(node):
            targets = [int(head)]
        else:
            raise UnknownStudyKey(path, head)
        for index in targets:
            if rest:
                _set(node[index], rest, value, path)
            elif value is DELETE:
                raise UnknownStudyKey(path, "DELETE of a list element")
            else:
                node[index] = copy.deepcopy(value)
        return
    if isinstance(node, dict) and not rest and isinstance(value, New):
        _add(node, head, value, path)
        return
    if not isinstance(node, dict) or head not in node:
        raise UnknownStudyKey(path, head)
    if rest:
        _set(node[head], rest, value, path)
    elif value is DELETE:
        del node[head]
    else:
        node[head] = copy.deepcopy(value)


def _add(container: dict[str, Any], key: str, new: New, path: str) -> None:
    if key in container:
        raise KnownStudyKey(path)
    container[key] = copy.deepcopy(new.value)


# ----------------------------------------------------------------------------------------- TOML


def dumps(data: Mapping[str, Any]) -> str:
    """TOML text for study-shaped data: tables of scalars, arrays of tables, inline tables."""
    lines: list[str] = []
    _table(lines, data, prefix="")
    return "\n".join(lines).strip() + "\n"


def _table(lines: list[str], table: Mapping[str, Any], *, prefix: str) -> None:
    subtables = {k: v for k, v in table.items() if isinstance(v, Mapping)}
    arrays = {
        k: v
        for k, v in table.items()
        if isinstance(v, list) and v and all(isinstance(e, Mapping) for e in v) and not prefix
    }
    for key, value in table.items():
        if key not in subtables and key not in arrays:
            lines.append(f"{_key(key)} = {_value(value)}")
    for key, value in subtables.items():
        name = f"{prefix}{_key(key)}"
        lines += ["", f"[{name}]"]
        _table(lines, value, prefix=f"{name}.")
    for key, elements in arrays.items():
        for element in elements:
            lines += ["", f"[[{prefix}{_key(key)}]]"]
            for sub, value in element.items():
                lines.append(f"{_key(sub)} = {_value(value)}")


def _key(key: str) -> str:
    return key if key.replace("_", "").replace("-", "").isalnum() else json.dumps(key)


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        # A JSON string is a TOML basic string, once DEL (which JSON leaves raw) is escaped too.
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{_key(k)} = {_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"no TOML for {value!r}")
