"""Every bus topic's decoder, the batch decoder and the rejection classifier against input
near the schema (property-based). Each example starts from a valid message of the topic,
encoded as a service would, and breaks it in one way: a field dropped, an unknown one added,
a field of another JSON type, NaN / Infinity / an enormous number, an int out of range, a
vector of the wrong length, another schema version, invalid UTF-8, the bytes cut short,
deep nesting, an empty payload. Whatever comes in, ``decode`` returns a message that
re-encodes into a document the published JSON schema accepts, or raises
``InvalidInputError`` naming the field; ``invalid_reason`` (what the services count a
rejection as) names the fault's kind. Nothing else ever escapes.

The topics are enumerated from the code (``TOPIC_SCHEMAS``, the key builders, the message
classes, the batched streams): a topic added without fuzz coverage fails here.
"""

from __future__ import annotations

import functools
import inspect
import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import jsonschema_rs
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from orthosis.errors import InvalidInputError
from orthosis.wire import keys, messages
from orthosis.wire.messages import INT64_MAX, Message, decode, encode
from orthosis.wire.tick_batches import (
    BATCH_FORMAT,
    STREAM_OF_TOPIC,
    BatchItem,
    decode_batch,
    encode_batch,
)
from orthosis.wire.topic_schemas import TOPIC_SCHEMAS, json_schema, schema_of_topic
from orthosis_services.bus.rejections import invalid_reason

TOPICS = sorted(TOPIC_SCHEMAS)
# What the services count a refused message as (``rejections.invalid_reason``).
REASONS = frozenset(
    {
        "not_json",
        "non_finite",
        "wrong_length",
        "missing_field",
        "unknown_field",
        "wrong_schema_version",
        "invalid_value",
    }
)
# Derandomised, no example database: CI runs exactly the examples a developer ran.
FUZZ = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
_MARK = "\0mutated\0"  # a leaf replaced by a raw JSON token after serialisation
Path = tuple[str | int, ...]


# -- valid messages ------------------------------------------------------------------------

FINITE_JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**40), 2**40)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner),
    max_leaves=6,
)


def valid_documents(node: dict[str, Any], defs: dict[str, Any]) -> st.SearchStrategy[Any]:
    """JSON documents meeting the JSON schema ``node`` (the keywords pydantic emits for our
    messages); cross-field rules are left to ``decode``, which filters."""
    if "$ref" in node:
        return valid_documents(defs[node["$ref"].rsplit("/", 1)[-1]], defs)
    if "const" in node:
        return st.just(node["const"])
    if "enum" in node:
        return st.sampled_from(node["enum"])
    for union in ("anyOf", "oneOf"):
        if union in node:
            return st.one_of([valid_documents(option, defs) for option in node[union]])
    kind = node.get("type")
    if kind == "object":
        properties = node.get("properties")
        if not properties:
            return st.dictionaries(st.text(max_size=8), FINITE_JSON, max_size=3)
        # A union's tag (a constant) is always given: without it no variant can be told.
        required = set(node.get("required", [])) | {
            name for name, sub in properties.items() if "const" in sub
        }
        drawn = {name: valid_documents(sub, defs) for name, sub in properties.items()}
        return st.fixed_dictionaries(
            {name: drawn[name] for name in properties if name in required},
            optional={name: drawn[name] for name in properties if name not in required},
        )
    if kind == "integer":
        low, high = node.get("minimum", 0), node.get("maximum", INT64_MAX)
        return st.integers(low, min(high, low + 1000)) | st.integers(low, high)
    if kind == "number":
        return st.floats(node.get("minimum", -1e9), node.get("maximum", 1e9), allow_nan=False)
    if kind == "string":
        low, high = node.get("minLength", 0), node.get("maxLength", 16)
        if "pattern" in node:
            return st.from_regex(node["pattern"], fullmatch=True).filter(
                lambda text: low <= len(text) <= high
            )
        return st.text(min_size=low, max_size=min(high, low + 16))
    if kind == "boolean":
        return st.booleans()
    if kind == "array":
        low = node.get("minItems", 0)
        high = min(node.get("maxItems", low + 4), low + 4)
        return st.lists(valid_documents(node.get("items", {}), defs), min_size=low, max_size=high)
    if kind == "null":
        return st.none()
    return FINITE_JSON


@functools.cache
def published(schema: type[Message]) -> dict[str, Any]:
    return json_schema(schema)


@functools.cache
def schema_validator(schema: type[Message]) -> Any:
    return jsonschema_rs.validator_for(published(schema))


@functools.cache
def valid_messages(schema: type[Message]) -> st.SearchStrategy[Message]:
    document = published(schema)

    def decoded(drawn: Any) -> Message | None:
        try:
            return decode(schema, json.dumps(drawn))
        except InvalidInputError:
            return None  # a cross-field rule (an acknowledgement's reason, the thresholds)

    drawn = valid_documents(document, document.get("$defs", {})).map(decoded)
    return drawn.filter(lambda message: message is not None)  # type: ignore[return-value]


# -- the property every decode must have -----------------------------------------------------


@dataclass(frozen=True)
class Refusal:
    where: str  # the field ``decode`` named, "<message>" for the payload as a whole
    reason: str  # what the services count it as


def leaves(value: Any, path: Path = ()) -> Iterator[tuple[Path, Any]]:
    if isinstance(value, dict):
        for key, child in value.items():
            yield from leaves(child, (*path, key))
    elif isinstance(value, list):
        for index, child in enumerate(value):
            yield from leaves(child, (*path, index))
    else:
        yield path, value


def decode_or_refuse(schema: type[Message], payload: bytes) -> Message | Refusal:
    """``decode`` held to its contract: a valid message, or ``InvalidInputError`` naming the
    field; any other exception fails the test."""
    try:
        message = decode(schema, payload)
    except InvalidInputError as error:
        prefix = f"{schema.__name__}: field "
        text = str(error)
        assert text.startswith(prefix), text
        quote = text[len(prefix)]  # the field as repr() shows it
        where = text[len(prefix) + 1 :].split(quote, 1)[0]
        reason = invalid_reason(schema, payload)
        assert reason in REASONS, (reason, text)
        return Refusal(where, reason)
    assert type(message) is schema
    encoded = encode(message)
    document = json.loads(encoded)
    # What was accepted is a message of the published schema (shape, ranges, versions) ...
    schema_validator(schema).validate(document)
    # ... with no NaN, infinity or out-of-range int left anywhere in it ...
    for path, leaf in leaves(message.model_dump()):
        if isinstance(leaf, float):
            assert math.isfinite(leaf), (path, leaf)
        if isinstance(leaf, int) and not isinstance(leaf, bool) and path[0] not in free(schema):
            assert 0 <= leaf <= INT64_MAX, (path, leaf)
    # ... and it travels on unchanged.
    assert decode(schema, encoded) == message
    return message


@functools.cache
def free(schema: type[Message]) -> frozenset[str]:
    """Top-level fields holding free-form JSON objects (a model document, event details)."""
    properties = published(schema)["properties"]
    return frozenset(
        name
        for name, node in properties.items()
        if node.get("type") == "object" and "properties" not in node
    )


def dumps(document: Any, token: str | None = None) -> bytes:
    """The document as JSON, the leaf ``_MARK`` replaced by the raw ``token``."""
    text = json.dumps(document)
    if token is not None:
        text = text.replace(json.dumps(_MARK), token, 1)
    return text.encode()


def replaced(document: Any, path: Path, value: Any) -> Any:
    copy = json.loads(json.dumps(document))
    parent = copy
    for part in path[:-1]:
        parent = parent[part]
    parent[path[-1]] = value
    return copy


# -- mutations near the schema ------------------------------------------------------------
# Each draws one way to break a valid document and says what must come of it: a refusal
# naming ``field`` (None: any field) with ``reason`` (None: any), or None: either outcome,
# as long as the property holds.


@dataclass(frozen=True)
class Broken:
    payload: bytes
    refused_at: str | None = None
    reason: str | tuple[str, ...] | None = None  # a tuple: any of these
    must_refuse: bool = False


Mutation = Callable[[type[Message], dict[str, Any], st.DataObject], Broken]
OTHER_TYPES = st.sampled_from(["text", 7, -3, 2.5, True, False, None, [], [1, 2], {}, {"a": 1}])
NON_FINITE = st.sampled_from(["NaN", "Infinity", "-Infinity", "1e400", "-1e400"])
OUT_OF_RANGE = st.sampled_from([-1, -(2**63), INT64_MAX + 1, 2**64, 10**30])
INVALID_UTF8 = st.sampled_from([b"\xff", b"\xfe", b"\xc3", b"\x80", b"\xed\xa0\x80", b"\xc0\xaf"])


def intact(schema: type[Message], document: dict[str, Any], data: st.DataObject) -> Broken:
    return Broken(dumps(document))


def drop_field(schema: type[Message], document: dict[str, Any], data: st.DataObject) -> Broken:
    field = data.draw(st.sampled_from(sorted(document)), label="dropped")
    rest = {name: value for name, value in document.items() if name != field}
    if field in published(schema).get("required", []):
        return Broken(dumps(rest), field, "missing_field", must_refuse=True)
    return Broken(dumps(rest))  # it has a default


def unknown_field(schema: type[Message], document: dict[str, Any], data: st.DataObject) -> Broken:
    name = data.draw(st.from_regex(r"[A-Za-z_]{1,10}", fullmatch=True), label="unknown field")
    assume(name not in published(schema)["properties"])
    value = data.draw(FINITE_JSON, label="its value")
    return Broken(dumps({**document, name: value}), name, "unknown_field", must_refuse=True)


def other_type(schema: type[Message], document: dict[str, Any], data: st.DataObject) -> Broken:
    path = data.draw(st.sampled_from([path for path, _ in leaves(document) if path]), label="at")
    value = data.draw(OTHER_TYPES, label="value")
    return Broken(dumps(replaced(document, path, value)), str(path[0]))


def non_finite(schema: type[Message], document: dict[str, Any], data: st.DataObject) -> Broken:
    numbers = [
        path
        for path, leaf in leaves(document)
        if isinstance(leaf, int | float) and not isinstance(leaf, bool)
    ]
    assume(numbers)
    path = data.draw(st.sampled_from(numbers), label="at")
    token = data.draw(NON_FINITE, label="token")
    payload = dumps(replaced(document, path, _MARK), token)
    # The version is a constant: any other value, NaN too, is another schema version. A
    # NaN in an enum or a range-checked setting fails that check first: an invalid value.
    reason: str | tuple[str, ...] = "non_finite"
    if path == ("schema_version",):
        reason = "wrong_schema_version"
    elif not _plain_numbers(published(schema)["properties"][str(path[0])]):
        reason = ("non_finite", "invalid_value")
    return Broken(payload, str(path[0]), reason, must_refuse=True)


def _plain_numbers(node: dict[str, Any]) -> bool:
    """Whether a field holds ints, or floats without a range, or arrays of them."""
    for option in node.get("anyOf", [node]):
        kind = option.get("type")
        if kind == "array":
            if not _plain_numbers(option["items"]):
                return False
        elif not (kind in ("integer", "null") or (kind == "number" and "maximum" not in option)):
            return False
    return True


def int_out_of_range(
    schema: type[Message], document: dict[str, Any], data: st.DataObject
) -> Broken:
    ints = [
        path
        for path, leaf in leaves(document)
        if type(leaf) is int and path[0] not in free(schema) and path[0] != "schema_version"
    ]
    assume(ints)
    path = data.draw(st.sampled_from(ints), label="at")
    value = data.draw(OUT_OF_RANGE, label="value")
    payload = dumps(replaced(document, path, value))
    return Broken(payload, str(path[0]), "invalid_value", must_refuse=True)


def wrong_length(schema: type[Message], document: dict[str, Any], data: st.DataObject) -> Broken:
    arrays = [
        (path, value)
        for path, value in _containers(document)
        if isinstance(value, list) and path and path[0] not in free(schema)
    ]
    assume(arrays)
    path, array = data.draw(st.sampled_from(arrays), label="at")
    shorter: bool = data.draw(st.booleans(), label="shorter")
    if array and shorter:
        longer_or_shorter = array[: data.draw(st.integers(0, len(array) - 1), label="length")]
    else:
        extra = array[-1] if array else 0.0
        longer_or_shorter = array + [extra] * data.draw(st.integers(1, 3), label="extra")
    payload = dumps(replaced(document, path, longer_or_shorter))
    node = published(schema)["properties"].get(str(path[0]), {})
    fixed = len(path) == 1 and node.get("minItems") == node.get("maxItems") is not None
    if fixed:
        return Broken(payload, str(path[0]), "wrong_length", must_refuse=True)
    return Broken(payload, str(path[0]))


def _containers(value: Any, path: Path = ()) -> Iterator[tuple[Path, Any]]:
    if isinstance(value, dict | list):
        yield path, value
        children = value.items() if isinstance(value, dict) else enumerate(value)
        for key, child in children:
            yield from _containers(child, (*path, key))


def schema_version(schema: type[Message], document: dict[str, Any], data: st.DataObject) -> Broken:
    version = data.draw(st.sampled_from([0, 2, 3, 255, -1, 2**64, "2", "v1", None]), label="v")
    payload = dumps({**document, "schema_version": version})
    reason = "wrong_schema_version" if type(version) is int and version < 2**63 else None
    return Broken(payload, "schema_version", reason, must_refuse=True)


def invalid_utf8(schema: type[Message], document: dict[str, Any], data: st.DataObject) -> Broken:
    payload = dumps(document)
    at = data.draw(st.integers(0, len(payload)), label="at")
    bad = data.draw(INVALID_UTF8, label="bytes")
    return Broken(payload[:at] + bad + payload[at:], "<message>", "not_json", must_refuse=True)


def truncated(schema: type[Message], document: dict[str, Any], data: st.DataObject) -> Broken:
    payload = dumps(document)
    cut = data.draw(st.integers(0, len(payload) - 1), label="cut at")
    return Broken(payload[:cut], "<message>", "not_json", must_refuse=True)


def deep_nesting(schema: type[Message], document: dict[str, Any], data: st.DataObject) -> Broken:
    field = data.draw(st.sampled_from(sorted(document)), label="field")
    depth = data.draw(st.sampled_from([2, 50, 255, 256, 1000, 100_000]), label="depth")
    opening, closing = data.draw(st.sampled_from([("[", "]"), ('{"a":', "}")]), label="kind")
    nested = opening * depth + "0" + closing * depth
    payload = dumps(replaced(document, (field,), _MARK), nested)
    if depth > 256:  # beyond the JSON parser's recursion limit: refused whatever the field
        return Broken(payload, "<message>", "not_json", must_refuse=True)
    return Broken(payload, field)


def lone_surrogate(schema: type[Message], document: dict[str, Any], data: st.DataObject) -> Broken:
    texts = [path for path, leaf in leaves(document) if isinstance(leaf, str)]
    assume(texts)
    path = data.draw(st.sampled_from(texts), label="at")
    token = data.draw(st.sampled_from(['"\\ud800"', '"\\udfff"', '"a\\ud83d"']), label="token")
    payload = dumps(replaced(document, path, _MARK), token)
    return Broken(payload, "<message>", "not_json", must_refuse=True)


def not_an_object(schema: type[Message], document: dict[str, Any], data: st.DataObject) -> Broken:
    payload = data.draw(
        st.sampled_from([b"", b"   ", b"null", b"[]", b"1", b'"text"', b"true", b"{", b"}"]),
        label="payload",
    )
    return Broken(payload, "<message>", "not_json", must_refuse=True)


def duplicate_key(schema: type[Message], document: dict[str, Any], data: st.DataObject) -> Broken:
    field = data.draw(st.sampled_from(sorted(document)), label="field")
    value = data.draw(OTHER_TYPES, label="second value")
    text = dumps(document).decode()
    return Broken(f"{text[:-1]}, {json.dumps(field)}: {json.dumps(value)}}}".encode(), field)


MUTATIONS: tuple[Mutation, ...] = (
    intact,
    drop_field,
    unknown_field,
    other_type,
    non_finite,
    int_out_of_range,
    wrong_length,
    schema_version,
    invalid_utf8,
    truncated,
    deep_nesting,
    lone_surrogate,
    not_an_object,
    duplicate_key,
)


@pytest.mark.parametrize("topic", TOPICS)
@FUZZ
@given(data=st.data())
def test_a_topic_decoder_accepts_a_valid_message_or_names_the_fault(
    topic: str, data: st.DataObject
) -> None:
    schema = TOPIC_SCHEMAS[topic]
    message = data.draw(valid_messages(schema), label="valid message")
    encoded = encode(message)
    assert decode_or_refuse(schema, encoded) == message
    mutation = data.draw(st.sampled_from(MUTATIONS), label="mutation")
    broken = mutation(schema, json.loads(encoded), data)
    outcome = decode_or_refuse(schema, broken.payload)
    if isinstance(outcome, Refusal):
        if broken.refused_at is not None:
            assert outcome.where.split(".")[0] in (broken.refused_at, "<message>"), outcome
        if broken.reason is not None:
            reasons = broken.reason if isinstance(broken.reason, tuple) else (broken.reason,)
            assert outcome.reason in reasons, (outcome, broken.payload[:200])
    else:
        assert not broken.must_refuse, f"{mutation.__name__} accepted: {broken.payload[:200]!r}"


# Regressions the fuzz found, fixed in ``orthosis.wire.messages`` and ``tick_batches``.
EVENT = {"device": "d1", "service": "s", "kind": "k", "severity": "info", "text": "t",
         "wall_time_ns": 1}  # fmt: skip
ANNOUNCEMENT = {"device": "d1", "model_version": 1, "oracle_updates": 0, "sensor_time_ns": 0,
                "tick": 0}  # fmt: skip


@FUZZ
@given(value=FINITE_JSON, token=NON_FINITE)
@example(value=[], token="NaN")  # Event.details {"a": [NaN]} was accepted, re-encoded as null
@example(value=1, token="1e400")
def test_no_free_form_object_carries_a_non_finite_number(value: Any, token: str) -> None:
    cases: list[tuple[type[Message], str, dict[str, Any]]] = [
        (messages.Event, "details", EVENT),
        (messages.ModelAnnouncement, "model", ANNOUNCEMENT),
    ]
    for schema, field, base in cases:
        payload = dumps({**base, field: {"a": [value, _MARK]}}, token)
        assert decode_or_refuse(schema, payload) == Refusal(field, "non_finite")


@FUZZ
@given(value=st.integers(INT64_MAX + 1, 2**80) | st.integers(max_value=-1))
@example(value=2**64)  # was accepted as a sensor time: the recorder's MCAP writer then failed
def test_an_int_beyond_int64_or_negative_is_refused(value: int) -> None:
    emg = {"device": "d1", "seq": 0, "sensor_time_ns": value, "kind": "raw", "emg": [0.0] * 8}
    assert decode_or_refuse(messages.EmgSample, dumps(emg)) == Refusal(
        "sensor_time_ns", "invalid_value"
    )
    press = {"device": "d1", "seq": value, "pressed": True, "wall_time_ns": 0}
    assert decode_or_refuse(messages.Override, dumps(press)) == Refusal("seq", "invalid_value")


# -- every topic is covered --------------------------------------------------------------------


def device_keys() -> Iterator[str]:
    """Every concrete per-device key the key module builds (wildcards and presence aside)."""
    for name, builder in inspect.getmembers(keys, inspect.isfunction):
        parameters = list(inspect.signature(builder).parameters)
        if parameters == ["device"] and name not in ("device_root", "check_device_id"):
            yield builder("d1")
        elif parameters == ["device", "modality"]:
            yield from (builder("d1", modality) for modality in keys.Modality)


def test_every_topic_has_a_schema_and_every_message_type_a_topic() -> None:
    """``TOPICS`` drives the fuzz: a key, a batched topic or a message type it does not
    reach fails here, so that nothing new travels unfuzzed."""
    root = keys.device_root("d1") + "/"
    topics = {
        key.removeprefix(root)
        for key in device_keys()
        if "*" not in key and "/alive/" not in key and key.startswith(root)
    }
    assert topics, "no key builders found"
    assert topics - set(TOPICS) == set(), "keys without a schema, hence without fuzz coverage"
    assert set(STREAM_OF_TOPIC) <= set(TOPICS)
    concrete = {
        cls
        for _, cls in inspect.getmembers(messages, inspect.isclass)
        if issubclass(cls, Message) and cls.__module__ == messages.__name__
    } - {Message, messages.SensorMessage}
    assert concrete - set(TOPIC_SCHEMAS.values()) == set(), "message types on no topic"


# -- batches --------------------------------------------------------------------------------

DEVICES = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
BATCHED = sorted(STREAM_OF_TOPIC)


@st.composite
def batch_items(draw: st.DrawFn) -> BatchItem:
    device, topic = draw(DEVICES, label="device"), draw(st.sampled_from(BATCHED), label="topic")
    schema = TOPIC_SCHEMAS[topic]
    message = draw(valid_messages(schema)).model_copy(update={"device": device})
    return BatchItem(device, topic, encode(message))


BAD_DEVICES = st.sampled_from(["d1/x", "*", "**", "$d", "a b", "x" * 65, "d?", "é", ""])
BAD_HEADERS = st.sampled_from(
    [b"", b"orthosis-batch/2", b"orthosis-batch/1 ", b"orthosis-batch/1\r", b"ORTHOSIS-BATCH/1",
     b"\xef\xbb\xbforthosis-batch/1", b"orthosis-batch/1\torthosis"]
)  # fmt: skip


def check_batch(payload: bytes) -> list[BatchItem] | str:
    """``decode_batch`` held to its contract: items, each a concrete key of a valid device id
    whose message is then held to its topic's contract, or ``InvalidInputError``."""
    try:
        items = decode_batch(payload)
    except InvalidInputError as error:
        assert str(error).startswith("batch: "), error  # noqa: PT017
        return str(error)
    assert len(items) <= payload.count(b"\n")
    for item in items:
        assert keys.check_device_id(item.device) == item.device
        key = f"{keys.ROOT}/{item.device}/{item.topic}"
        assert keys.device_of(key) == item.device
        assert item.topic
        assert item.topic.isascii()
        assert b"\n" not in item.payload
        schema = schema_of_topic(item.topic)
        if schema is not None:
            decode_or_refuse(schema, item.payload)
    return items


@FUZZ
@given(good=DEVICES, bad=BAD_DEVICES)
@example(good="d1", bad="d1/x")  # was accepted: orthosis/d1/x/intent, a key of d1 unguarded
def test_a_batch_line_of_an_invalid_device_id_is_refused(good: str, bad: str) -> None:
    intent = encode(messages.IntentMessage(
        device="d1", seq=0, sensor_time_ns=0, intent=0, ensemble_probabilities=[0.2, 0.6, 0.2],
        model_version=0, config_version=0,
    ))  # fmt: skip
    batch = encode_batch([BatchItem(good, "intent", intent), BatchItem(bad, "intent", intent)])
    fault = check_batch(batch)
    assert isinstance(fault, str)
    assert "line 3" in fault


@FUZZ
@given(items=st.lists(batch_items(), min_size=1, max_size=4), data=st.data())
def test_a_batch_decodes_to_valid_items_or_names_the_fault(
    items: list[BatchItem], data: st.DataObject
) -> None:
    intact = encode_batch(items)
    assert check_batch(intact) == items
    lines = intact.split(b"\n")
    line = data.draw(st.integers(2, len(lines)), label="line")
    device, topic, message = lines[line - 1].split(b"\t", 2)
    how = data.draw(
        st.sampled_from(["header", "device", "tab dropped", "tab added", "empty line", "crlf",
                         "trailing newline", "cut", "utf8", "topic", "empty message"]),
        label="how",
    )  # fmt: skip
    must_refuse = True
    if how == "header":
        lines[0] = data.draw(BAD_HEADERS, label="header")
    elif how == "device":
        lines[line - 1] = b"\t".join([data.draw(BAD_DEVICES).encode(), topic, message])
    elif how == "tab dropped":
        keep = data.draw(st.sampled_from([device + topic, device]), label="kept")
        lines[line - 1] = keep + b"\t" + (message if keep != device else topic + message)
    elif how == "tab added":
        # A tab inside the device shifts the fields: a valid shape, an unknown topic.
        at = data.draw(st.integers(1, max(1, len(device) - 1)), label="at")
        lines[line - 1] = b"\t".join([device[:at], device[at:] or b"x", topic, message])
        must_refuse = False
    elif how == "empty line":
        lines.insert(line - 1, b"")
    elif how == "crlf":
        lines = [part + b"\r" for part in lines[:-1]] + lines[-1:]
    elif how == "trailing newline":
        lines.append(b"")
    elif how == "topic":
        lines[line - 1] = b"\t".join([device, data.draw(st.sampled_from([b"", b"\xe9"])), message])
    else:
        must_refuse = False
        if how == "empty message":
            lines[line - 1] = b"\t".join([device, topic, b""])
        payload = b"\n".join(lines)
        at = data.draw(st.integers(0, len(payload)), label="at")
        if how == "cut":
            lines = [payload[:at]]
        elif how == "utf8":
            lines = [payload[:at] + data.draw(INVALID_UTF8) + payload[at:]]
    outcome = check_batch(b"\n".join(lines))
    if must_refuse:
        assert isinstance(outcome, str), f"{how}: accepted {outcome}"


def test_an_empty_batch_is_refused_and_a_header_alone_holds_nothing() -> None:
    assert isinstance(check_batch(b""), str)
    assert check_batch(BATCH_FORMAT) == []
