"""Hypothesis strategies from a JSON Schema: the subset pydantic writes for the wire protocol.

hypothesis-jsonschema would do this, but its last release (0.23.1) calls a hypothesis internal
that current hypothesis no longer has; this is the part of it our schema needs. A keyword it
does not know is an error, never silently ignored, so a schema change cannot make the fuzz tests
generate less than they claim. Sizes are capped (at most 6 items and 24 characters unless the
schema demands more): the point is shapes and boundaries, not volume.
"""

from __future__ import annotations

from typing import Any

from hypothesis import strategies as st

KNOWN = {
    "$defs",
    "$ref",
    "additionalProperties",
    "anyOf",
    "const",
    "default",
    "description",
    "discriminator",
    "enum",
    "exclusiveMinimum",
    "exclusiveMaximum",
    "items",
    "maxItems",
    "maxLength",
    "maxProperties",
    "maximum",
    "minItems",
    "minLength",
    "minimum",
    "oneOf",
    "pattern",
    "patternProperties",
    "properties",
    "required",
    "title",
    "type",
    "$schema",
}
MAX_ITEMS = 6
MAX_CHARS = 24


def from_schema(schema: dict, root: dict | None = None) -> st.SearchStrategy[Any]:
    root = schema if root is None else root
    unknown = set(schema) - KNOWN
    if unknown:
        raise NotImplementedError(f"JSON Schema keywords {sorted(unknown)}")
    if "$ref" in schema:
        return st.deferred(lambda: from_schema(_resolve(root, schema["$ref"]), root))
    if "const" in schema:
        return st.just(schema["const"])
    if "enum" in schema:
        return st.sampled_from(schema["enum"])
    for key in ("oneOf", "anyOf"):
        if key in schema:
            return st.one_of([from_schema(s, root) for s in schema[key]])
    kind = schema.get("type")
    if isinstance(kind, list):
        return st.one_of([from_schema({**schema, "type": k}, root) for k in kind])
    if kind == "object":
        return _object(schema, root)
    if kind == "array":
        low = schema.get("minItems", 0)
        high = min(schema.get("maxItems", MAX_ITEMS), max(low, MAX_ITEMS))
        return st.lists(from_schema(schema.get("items", {}), root), min_size=low, max_size=high)
    if kind == "string":
        if "pattern" in schema:
            return st.from_regex(schema["pattern"], fullmatch=True)
        low = schema.get("minLength", 0)
        return st.text(
            min_size=low, max_size=min(schema.get("maxLength", MAX_CHARS), max(low, MAX_CHARS))
        )
    if kind == "integer":
        low, high = _bounds(schema, integer=True)
        edges = [b for b in (low, high) if b is not None]
        return st.one_of(st.sampled_from(edges), st.integers(low, high)) if edges else st.integers()
    if kind == "number":
        low, high = _bounds(schema, integer=False)
        floats = st.floats(
            low,
            high,
            allow_nan=False,
            allow_infinity=False,
            exclude_min="exclusiveMinimum" in schema,
            exclude_max="exclusiveMaximum" in schema,
        )
        ints = st.integers(
            None if low is None else int(low) + 1, None if high is None else int(high) - 1
        )
        return st.one_of(floats, ints)  # a JSON integer is a fine float
    if kind == "boolean":
        return st.booleans()
    if kind == "null":
        return st.none()
    if kind is None:  # anything: a small JSON value
        return _any_json()
    raise NotImplementedError(f"JSON Schema type {kind!r}")


def _object(schema: dict, root: dict) -> st.SearchStrategy[dict]:
    properties = schema.get("properties", {})
    required = set(schema.get("required", ()))
    fixed = {name: from_schema(sub, root) for name, sub in properties.items() if name in required}
    optional = {
        name: from_schema(sub, root) for name, sub in properties.items() if name not in required
    }
    base = st.fixed_dictionaries(fixed, optional=optional)
    extra = schema.get("patternProperties") or {}
    if not extra and schema.get("additionalProperties") is True:
        extra = {"^[a-z]{1,8}$": {}}
    if not extra:
        return base
    ((pattern, sub),) = extra.items()
    limit = min(schema.get("maxProperties", MAX_ITEMS), MAX_ITEMS)
    more = st.dictionaries(
        st.from_regex(pattern, fullmatch=True), from_schema(sub, root), max_size=limit
    )
    return st.tuples(base, more).map(lambda pair: {**pair[1], **pair[0]})


def _bounds(schema: dict, *, integer: bool):
    low = schema.get("minimum", schema.get("exclusiveMinimum"))
    high = schema.get("maximum", schema.get("exclusiveMaximum"))
    if integer:
        if "exclusiveMinimum" in schema:
            low += 1
        if "exclusiveMaximum" in schema:
            high -= 1
    return low, high


def _any_json() -> st.SearchStrategy[Any]:
    leaves = (
        st.none()
        | st.booleans()
        | st.integers()
        | st.floats(allow_nan=False, allow_infinity=False)
        | st.text(max_size=MAX_CHARS)
    )
    return st.recursive(
        leaves,
        lambda inner: (
            st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3)
        ),
        max_leaves=8,
    )


def _resolve(root: dict, ref: str) -> dict:
    if not ref.startswith("#/"):
        raise NotImplementedError(f"$ref {ref!r}")
    node = root
    for part in ref[2:].split("/"):
        node = node[part]
    return node
