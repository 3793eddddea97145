"""Every bus topic's decoder against JSON near its schema (property-based): documents drawn
from the topic's published JSON schema, then broken — a field dropped, replaced by arbitrary
JSON, by NaN or by an enormous number, an unknown field added, the text cut short. The
decoder either returns a valid message or raises ``InvalidInputError`` naming the schema;
nothing else ever escapes it, and what it accepts encodes stably."""

from __future__ import annotations

import json
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from orthosis.errors import InvalidInputError
from orthosis.wire.messages import Message, decode, encode
from orthosis.wire.topic_schemas import TOPIC_SCHEMAS, json_schema

SCHEMAS = sorted(set(TOPIC_SCHEMAS.values()), key=lambda schema: schema.__name__)
LEAVES = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8)
ANY_JSON = st.recursive(
    LEAVES,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner),
    max_leaves=6,
)


def documents(node: dict[str, Any], defs: dict[str, Any]) -> st.SearchStrategy[Any]:
    """Documents that (mostly) meet the JSON schema ``node``: the keywords pydantic emits for
    our messages. Whatever it misses, the decoder must still answer cleanly."""
    if "$ref" in node:
        return documents(defs[node["$ref"].rsplit("/", 1)[-1]], defs)
    if "const" in node:
        return st.just(node["const"])
    if "enum" in node:
        return st.sampled_from(node["enum"])
    for key in ("anyOf", "oneOf"):
        if key in node:
            return st.one_of([documents(option, defs) for option in node[key]])
    kind = node.get("type")
    if kind == "object":
        properties = node.get("properties", {})
        if not properties:
            return st.dictionaries(st.text(max_size=8), LEAVES, max_size=3)
        # A constant (a union's tag) is always given: without it no variant can be told.
        required = set(node.get("required", [])) | {
            name for name, sub in properties.items() if "const" in sub
        }
        return st.fixed_dictionaries(
            {name: documents(sub, defs) for name, sub in properties.items() if name in required},
            optional={
                name: documents(sub, defs)
                for name, sub in properties.items()
                if name not in required
            },
        )
    if kind == "integer":
        return st.integers(node.get("minimum", -(2**40)), node.get("maximum", 2**62))
    if kind == "number":
        return st.floats(node.get("minimum", -1e9), node.get("maximum", 1e9), allow_nan=False)
    if kind == "string":
        low, high = node.get("minLength", 0), min(node.get("maxLength", 12), 40)
        if "pattern" in node:
            return st.from_regex(node["pattern"], fullmatch=True).filter(
                lambda text: low <= len(text) <= node.get("maxLength", 10**6)
            )
        return st.text(min_size=low, max_size=max(low, high))
    if kind == "boolean":
        return st.booleans()
    if kind == "array":
        low = node.get("minItems", 0)
        high = min(node.get("maxItems", low + 4), low + 4)
        return st.lists(documents(node.get("items", {}), defs), min_size=low, max_size=high)
    if kind == "null":
        return st.none()
    return ANY_JSON


def near(document: Any, data: st.DataObject) -> str:
    """``document`` as JSON text, broken in one of several ways (or not at all)."""
    how = data.draw(st.sampled_from(["as is", "drop", "replace", "nan", "huge", "extra", "cut"]))
    if isinstance(document, dict) and document and how in ("drop", "replace", "nan", "huge"):
        field = data.draw(st.sampled_from(sorted(document)))
        if how == "drop":
            del document[field]
        elif how == "replace":
            document[field] = data.draw(ANY_JSON)
        else:
            token = "NaN" if how == "nan" else "1" + "0" * 400
            document[field] = "\0token\0"
            return json.dumps(document).replace('"\\u0000token\\u0000"', token, 1)
    elif isinstance(document, dict) and how == "extra":
        document[data.draw(st.text(min_size=1, max_size=8))] = data.draw(ANY_JSON)
    text = json.dumps(document)
    if how == "cut":
        return text[: data.draw(st.integers(0, max(0, len(text) - 1)))]
    return text


@pytest.mark.parametrize("schema", SCHEMAS, ids=lambda schema: schema.__name__)
def test_a_decoder_accepts_or_names_the_fault(schema: type[Message]) -> None:
    published = json_schema(schema)
    accepted = 0

    # Derandomised: the same examples on every run, so CI sees what a developer saw.
    @settings(
        max_examples=80,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(documents(published, published.get("$defs", {})), st.data())
    def check(document: Any, data: st.DataObject) -> None:
        nonlocal accepted
        payload = near(document, data)
        try:
            message = decode(schema, payload)
        except InvalidInputError as error:
            assert str(error).startswith(f"{schema.__name__}: "), error  # noqa: PT017
            return
        accepted += 1
        assert isinstance(message, schema)
        # Encoding is stable from the first round on. (Not equality with the decoded message:
        # a free-form dict, such as an announcement's model document before the follower
        # validates it, may carry an infinite number, which JSON encodes as null.)
        again = decode(schema, encode(message))
        assert encode(again) == encode(message)

    check()
    # The documents are near the schema, not noise: some of them are valid messages.
    assert accepted > 0
