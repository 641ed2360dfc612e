"""JSON encoding of bus messages, with a JSON Schema per message type generated from its dataclass.

The schema is built by introspecting the dataclass fields (float, int, str, bool, Literal, tuple, Optional and
nested tuples) and is shaped so that Foxglove's JSON Schema parser accepts it: every property has exactly one
`type`, arrays hold scalars or objects, there is no `null` and no `oneOf`. That fixes the JSON shape:

- float -> number, int -> integer, str -> string, bool -> boolean, Literal -> string (or integer) with `enum`;
- a tuple of one scalar type (Vec3, Mat3, `tuple[float, ...]`) -> an array of that scalar;
- a fixed tuple of fixed tuples of one scalar type (Mat2) -> one row-major array (covariances stay flat, like
  Mat3 already is);
- any other tuple (mixed types, or a variable-length tuple of tuples such as sonar scan points) -> an object
  with properties `_0`, `_1`, ... (arrays of those objects for variable-length tuples);
- Optional: the property is left out when the value is None.

JSON has no NaN or infinity. A non-finite float is left out of its place and written, as the string "NaN",
"Infinity" or "-Infinity", into the top-level object `_nonfinite`, keyed by the JSON Pointer of the place it
was left out of; an array of numbers holding a non-finite element is moved there whole, with the strings in
place of those elements. Foxglove then plots a gap, and `decode` rebuilds the exact message.

Decoding has a fast path: msgspec parses the JSON straight into the dataclass (or, for shapes it cannot map
directly, into a generated mirror Struct that is reshaped). It is taken only where its result is provably the
general path's: ASCII JSON with no escapes, no `_nonfinite`, no `null` for an Optional, no deep nesting; any
error there falls back to the general path, which alone decides what is accepted and raises ValueError.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import MISSING as _NO_DEFAULT
from typing import Any, Literal, TypeVar

import msgspec
from msgspec import UNSET, UnsetType

from roverd import topics

T = TypeVar("T")

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
NONFINITE_KEY = "_nonfinite"
METADATA_NAME = "roverd"  # the metadata record of a recording: wall-clock anchor, version, config
_TOKENS = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}
_TOKEN_SCHEMA: dict[str, Any] = {"type": "string", "enum": list(_TOKENS)}


class _Missing:
    """Marks a value that is left out of its place (None, or non-finite and moved to `_nonfinite`)."""


_GONE = _Missing()
_JSON = json.JSONDecoder()
# What json.dumps(obj, allow_nan=False, separators=(",", ":")) builds on every call, built once: the encoder
# keeps no state between calls, so its output is the same, without the construction per message.
_ENCODER = json.JSONEncoder(allow_nan=False, separators=(",", ":"))
Side = dict[str, Any]
Encoder = Callable[[Any, str, Side], Any]
Decoder = Callable[[Any, Mapping[str, Any], str], Any]


def _token(x: float) -> str:
    if math.isnan(x):
        return "NaN"
    return "Infinity" if x > 0 else "-Infinity"


def _from_token(v: Any, ptr: str) -> float:
    if isinstance(v, str) and v in _TOKENS:
        return _TOKENS[v]
    return _number(v, ptr)


def _number(v: Any, ptr: str) -> float:
    if type(v) is float:
        return v
    if isinstance(v, int | float) and not isinstance(v, bool):
        return float(v)
    raise ValueError(f"{ptr}: expected a number, got {v!r}")


def _never(v: Any, ptr: str) -> Any:
    raise ValueError(f"{ptr}: missing")


def _side_get(side: Mapping[str, Any], ptr: str) -> Any:
    if ptr not in side:
        raise ValueError(f"{ptr}: missing")
    return side[ptr]


# --- type nodes -----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Node:
    """One type in a message: its JSON schema and how to encode and decode a value of it."""

    schema: dict[str, Any]
    encode: Encoder  # (value, json pointer, side table) -> JSON value, or _GONE when left out
    decode: Decoder  # (JSON value or _GONE, side table, json pointer) -> Python value
    can_be_gone: bool  # may be left out of its place (so the property is not required)
    scalar: str | None = None  # "float" | "int" | "str" | "bool" for scalar nodes
    flat: bool = False  # an array of scalars (encodable with json.dumps as is, when finite)
    optional: bool = False  # left out when None


def _float_node() -> _Node:
    def enc(v: Any, ptr: str, side: Side) -> Any:
        x = float(v)
        if math.isfinite(x):
            return x
        side[ptr] = _token(x)
        return _GONE

    def dec(v: Any, side: Mapping[str, Any], ptr: str) -> float:
        if type(v) is float:
            return v
        if v is _GONE:
            return _from_token(_side_get(side, ptr), ptr)
        return _number(v, ptr)

    return _Node({"type": "number"}, enc, dec, can_be_gone=True, scalar="float")


def _plain_node(py: type, json_type: str, name: str, enum: tuple[Any, ...] | None = None) -> _Node:
    allowed = frozenset(enum) if enum is not None else None

    def enc(v: Any, ptr: str, side: Side) -> Any:
        return py(v)  # numpy scalars are not JSON-serialisable as they are

    def dec(v: Any, side: Mapping[str, Any], ptr: str) -> Any:
        if v is _GONE:
            raise ValueError(f"{ptr}: missing")
        if not isinstance(v, py) or (py is int and isinstance(v, bool)):
            raise ValueError(f"{ptr}: expected {json_type}, got {v!r}")
        if allowed is not None and v not in allowed:
            raise ValueError(f"{ptr}: {v!r} is not one of {sorted(allowed)}")
        return v

    schema: dict[str, Any] = {"type": json_type}
    if enum is not None:
        schema["enum"] = list(enum)
    return _Node(schema, enc, dec, can_be_gone=False, scalar=name)


def _scalar_node(tp: Any) -> _Node | None:
    if tp is float:
        return _float_node()
    if tp is bool:
        return _plain_node(bool, "boolean", "bool")
    if tp is int:
        return _plain_node(int, "integer", "int")
    if tp is str:
        return _plain_node(str, "string", "str")
    if typing.get_origin(tp) is Literal:
        values = typing.get_args(tp)
        kinds = {type(v) for v in values}
        if kinds == {str}:
            return _plain_node(str, "string", "str", values)
        if kinds == {int}:
            return _plain_node(int, "integer", "int", values)
        raise TypeError(f"Literal of mixed or unsupported types: {tp}")
    return None


def _array_node(item: _Node, length: int | None, description: str | None = None) -> _Node:
    """A homogeneous tuple of scalars as a JSON array (flat, row-major when it stands for a matrix)."""
    is_float = item.scalar == "float"
    item_enc, item_dec = item.encode, item.decode

    def enc(v: Any, ptr: str, side: Side) -> Any:
        if is_float:
            out = [float(x) for x in v]
            if all(map(math.isfinite, out)):
                return out
            side[ptr] = [x if math.isfinite(x) else _token(x) for x in out]
            return _GONE
        return [item_enc(x, ptr, side) for x in v]

    def dec(v: Any, side: Mapping[str, Any], ptr: str) -> tuple[Any, ...]:
        conv: Callable[[Any, str], Any]
        if v is _GONE:
            v = _side_get(side, ptr)  # only arrays of floats are ever moved to the side table
            conv = _from_token if is_float else _never
        elif is_float:
            conv = _number
        else:
            conv = lambda x, p: item_dec(x, side, p)  # noqa: E731
        if not isinstance(v, list):
            raise ValueError(f"{ptr}: expected an array, got {v!r}")
        if length is not None and len(v) != length:
            raise ValueError(f"{ptr}: expected {length} items, got {len(v)}")
        if conv is _number and all(type(x) is float for x in v):
            return tuple(v)  # the common case, several times faster than converting item by item
        return tuple(conv(x, ptr) for x in v)

    schema: dict[str, Any] = {"type": "array", "items": item.schema}
    if length is not None:
        schema["minItems"] = length
        schema["maxItems"] = length
    if description:
        schema["description"] = description
    return _Node(schema, enc, dec, can_be_gone=is_float, flat=True)


def _matrix_node(item: _Node, rows: int, cols: int) -> _Node:
    """A fixed tuple of fixed tuples of one scalar type, stored as one row-major array."""
    flat = _array_node(item, rows * cols, f"{rows}x{cols} matrix, row-major")

    def enc(v: Any, ptr: str, side: Side) -> Any:
        return flat.encode([x for row in v for x in row], ptr, side)

    def dec(v: Any, side: Mapping[str, Any], ptr: str) -> tuple[tuple[Any, ...], ...]:
        values = flat.decode(v, side, ptr)
        return tuple(values[r * cols : (r + 1) * cols] for r in range(rows))

    return _Node(flat.schema, enc, dec, can_be_gone=flat.can_be_gone)


def _object_node(items: list[_Node]) -> _Node:
    """A tuple of mixed types as an object with properties _0, _1, ... (None and non-finite left out)."""
    keys = [f"_{i}" for i in range(len(items))]

    def enc(v: Any, ptr: str, side: Side) -> Any:
        if len(v) != len(items):
            raise ValueError(f"{ptr}: expected {len(items)} items, got {len(v)}")
        out = {}
        for key, node, x in zip(keys, items, v, strict=True):
            e = node.encode(x, f"{ptr}/{key}", side)
            if e is not _GONE:
                out[key] = e
        return out

    def dec(v: Any, side: Mapping[str, Any], ptr: str) -> tuple[Any, ...]:
        if not isinstance(v, dict):
            raise ValueError(f"{ptr}: expected an object, got {v!r}")
        pairs = zip(keys, items, strict=True)
        return tuple(node.decode(v.get(key, _GONE), side, f"{ptr}/{key}") for key, node in pairs)

    schema = {
        "type": "object",
        "properties": {key: node.schema for key, node in zip(keys, items, strict=True)},
        "required": [key for key, node in zip(keys, items, strict=True) if not node.can_be_gone],
        "additionalProperties": False,
    }
    return _Node(schema, enc, dec, can_be_gone=False)


def _object_array_node(item: _Node) -> _Node:
    """A variable-length tuple of tuples as an array of objects."""

    def enc(v: Any, ptr: str, side: Side) -> Any:
        return [item.encode(x, f"{ptr}/{i}", side) for i, x in enumerate(v)]

    def dec(v: Any, side: Mapping[str, Any], ptr: str) -> tuple[Any, ...]:
        if not isinstance(v, list):
            raise ValueError(f"{ptr}: expected an array, got {v!r}")
        return tuple(item.decode(x, side, f"{ptr}/{i}") for i, x in enumerate(v))

    return _Node({"type": "array", "items": item.schema}, enc, dec, can_be_gone=False)


def _optional_node(inner: _Node) -> _Node:
    def enc(v: Any, ptr: str, side: Side) -> Any:
        return _GONE if v is None else inner.encode(v, ptr, side)

    def dec(v: Any, side: Mapping[str, Any], ptr: str) -> Any:
        if v is _GONE and ptr not in side:
            return None
        return inner.decode(v, side, ptr)

    return _Node(inner.schema, enc, dec, can_be_gone=True, optional=True)


def _homogeneous_scalar(args: tuple[Any, ...]) -> bool:
    return len(args) > 0 and all(a == args[0] for a in args) and _scalar_node(args[0]) is not None


def _node(tp: Any, where: str) -> _Node:
    """The node of a field annotation (`where` names the field for error messages)."""
    scalar = _scalar_node(tp)
    if scalar is not None:
        return scalar
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        if len(rest) != 1 or len(args) != 2:
            raise TypeError(f"{where}: only Optional[X] unions are supported, got {tp}")
        return _optional_node(_node(rest[0], where))
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            item_tp = args[0]
            if _scalar_node(item_tp) is not None:
                return _array_node(_node(item_tp, where), None)
            # Foxglove takes arrays of scalars or of objects only: each inner tuple becomes an object.
            if typing.get_origin(item_tp) is tuple and Ellipsis not in typing.get_args(item_tp):
                item = _object_node([_node(a, where) for a in typing.get_args(item_tp)])
            else:
                item = _object_node([_node(item_tp, where)])
            return _object_array_node(item)
        if _homogeneous_scalar(args):
            return _array_node(_node(args[0], where), len(args))
        if all(a == args[0] for a in args) and typing.get_origin(args[0]) is tuple:
            row = typing.get_args(args[0])
            if Ellipsis not in row and _homogeneous_scalar(row):
                return _matrix_node(_node(row[0], where), len(args), len(row))
        return _object_node([_node(a, where) for a in args])
    raise TypeError(f"{where}: unsupported field type {tp!r}")


# --- message codecs -----------------------------------------------------------------------------------------


class MessageCodec:
    """The JSON schema, encoder and decoder of one message dataclass."""

    def __init__(self, msg_type: type) -> None:
        if not dataclasses.is_dataclass(msg_type):
            raise TypeError(f"{msg_type!r} is not a dataclass")
        self.msg_type = msg_type
        self.name = f"{msg_type.__module__}.{msg_type.__qualname__}"
        hints = typing.get_type_hints(msg_type)
        fields = [f for f in dataclasses.fields(msg_type) if f.init]
        self._fields: list[tuple[str, _Node, str, bool]] = []
        for f in fields:
            node = _node(hints[f.name], f"{self.name}.{f.name}")
            has_default = f.default is not _NO_DEFAULT or f.default_factory is not _NO_DEFAULT
            self._fields.append((f.name, node, "/" + f.name, has_default))
        self._names = [name for name, *_ in self._fields]
        # Flat types (scalars and arrays of scalars only) take json.dumps directly unless a value is non-finite.
        self._flat = all(node.scalar is not None or node.flat for _, node, _, _ in self._fields)
        self.schema = self._make_schema()
        self.schema_bytes = json.dumps(self.schema, separators=(",", ":")).encode()
        fast = _fast_decoder(msg_type, hints, fields, self.decode_general)
        self._fast = fast is not None
        # decode, as one function: the fast path with the general one behind it.
        self.decoder: Callable[[bytes | str], Any] = fast if fast is not None else self.decode_general

    def _make_schema(self) -> dict[str, Any]:
        doc = (self.msg_type.__doc__ or "").strip().splitlines()
        properties = {name: node.schema for name, node, _, _ in self._fields}
        properties[NONFINITE_KEY] = {
            "type": "object",
            "description": (
                "Non-finite floats (JSON has none): JSON Pointer of the value left out -> 'NaN' | 'Infinity' | "
                "'-Infinity'; an array of numbers with a non-finite element is moved here whole."
            ),
            "properties": {},
            "additionalProperties": {
                "anyOf": [_TOKEN_SCHEMA, {"type": "array", "items": {"anyOf": [{"type": "number"}, _TOKEN_SCHEMA]}}]
            },
        }
        # A float-bearing field may be absent only when its pointer is in _nonfinite (Foxglove ignores allOf).
        conditions = [
            {
                "anyOf": [
                    {"required": [name]},
                    {"required": [NONFINITE_KEY], "properties": {NONFINITE_KEY: {"required": [ptr]}}},
                ]
            }
            for name, node, ptr, _ in self._fields
            if node.can_be_gone and not node.optional
        ]
        schema: dict[str, Any] = {
            "$schema": JSON_SCHEMA_DIALECT,
            "title": self.name,
            "description": doc[0] if doc else self.name,
            "type": "object",
            "properties": properties,
            "required": [name for name, node, _, _ in self._fields if not node.can_be_gone],
            "additionalProperties": False,
        }
        if conditions:
            schema["allOf"] = conditions
        return schema

    def encode(self, msg: Any) -> bytes:
        """The message as compact UTF-8 JSON."""
        if type(msg) is not self.msg_type:
            raise TypeError(f"expected {self.msg_type.__name__}, got {type(msg).__name__}")
        if self._flat:
            try:
                return _ENCODER.encode({name: getattr(msg, name) for name in self._names}).encode()
            except (ValueError, TypeError):
                pass  # a non-finite float or a numpy scalar: take the general path
        side: Side = {}
        out: dict[str, Any] = {}
        for name, node, ptr, _ in self._fields:
            v = node.encode(getattr(msg, name), ptr, side)
            if v is not _GONE:
                out[name] = v
        if side:
            out[NONFINITE_KEY] = side
        return _ENCODER.encode(out).encode()

    def decode_obj(self, obj: Any) -> Any:
        """A message from parsed JSON; ValueError when it does not fit the type."""
        if not isinstance(obj, dict):
            raise ValueError(f"{self.name}: expected a JSON object")
        side = obj.get(NONFINITE_KEY, {})
        if not isinstance(side, dict):
            raise ValueError(f"{self.name}: {NONFINITE_KEY} must be an object")
        kwargs: dict[str, Any] = {}
        for name, node, ptr, has_default in self._fields:
            v = obj.get(name, _GONE)
            if v is _GONE and ptr not in side and not node.optional:
                if not has_default:
                    raise ValueError(f"{self.name}: field {name} missing")
                continue  # a field added after the file was written: the dataclass default applies
            kwargs[name] = node.decode(v, side, ptr)
        try:
            return self.msg_type(**kwargs)
        except TypeError as exc:
            raise ValueError(f"{self.name}: {exc}") from exc

    def decode(self, data: bytes | str) -> Any:
        """A message from JSON bytes written by `encode`; ValueError on anything else."""
        return self.decoder(data)

    def decode_general(self, data: bytes | str) -> Any:
        """`decode` without the fast path (the reference the fast path must equal)."""
        try:
            obj = _JSON.decode(data if isinstance(data, str) else bytes(data).decode())
        except (UnicodeDecodeError, RecursionError) as exc:
            raise ValueError(f"{self.name}: not JSON: {exc}") from exc
        return self.decode_obj(obj)


# --- the fast decode path --------------------------------------------------------------------------------


_MAX_FLAT_BYTES = 1500  # longer input is first checked for deep nesting (Python's and msgspec's limits differ)
_MAX_BRACKETS = 200
_Convert = Callable[[Any], Any] | None  # reshapes one decoded mirror value (None: taken as it is)


def _optional_arg(tp: Any) -> Any:
    """X for Optional[X], else None."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        rest = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(rest) == 1 and len(typing.get_args(tp)) == 2:
            return rest[0]
    return None


def _is_scalar(tp: Any) -> bool:
    return _scalar_node(tp) is not None


def _is_array(tp: Any) -> bool:
    """A tuple msgspec reads as the JSON array of scalars the general path writes (matrices excluded)."""
    if typing.get_origin(tp) is not tuple:
        return False
    args = typing.get_args(tp)
    if len(args) == 2 and args[1] is Ellipsis:
        return _is_scalar(args[0])
    return _homogeneous_scalar(args)


def _mirror(tp: Any, where: str) -> tuple[Any, _Convert]:
    """The msgspec type that reads the JSON shape of `tp`, and how to turn its value into the field's value."""
    if _is_scalar(tp) or _is_array(tp):
        return tp, None
    if typing.get_origin(tp) is not tuple:
        raise TypeError(where)
    args = typing.get_args(tp)
    if len(args) == 2 and args[1] is Ellipsis:
        item_tp = args[0]
        items = list(typing.get_args(item_tp)) if typing.get_origin(item_tp) is tuple else [item_tp]
        if Ellipsis in items:
            raise TypeError(where)
        struct, conv = _object_mirror(items, where)
        return tuple.__class_getitem__((struct, ...)), lambda v: tuple(map(conv, v))
    if all(a == args[0] for a in args) and typing.get_origin(args[0]) is tuple:
        row = typing.get_args(args[0])
        if Ellipsis not in row and _homogeneous_scalar(row):
            rows, cols = len(args), len(row)
            flat = tuple.__class_getitem__((row[0],) * (rows * cols))
            return flat, lambda v: tuple(v[r * cols : (r + 1) * cols] for r in range(rows))
    struct, conv = _object_mirror(list(args), where)
    return struct, conv


def _object_mirror(items: list[Any], where: str) -> tuple[Any, Callable[[Any], Any]]:
    """A Struct with fields _0, _1, ... for a mixed tuple of scalars (Optional ones may be left out)."""
    fields: list[Any] = []
    optional = False
    for i, item in enumerate(items):
        inner = _optional_arg(item)
        if inner is not None and _is_scalar(inner):
            fields.append((f"f{i}", inner | UnsetType, UNSET))
            optional = True
        elif _is_scalar(item):
            fields.append((f"f{i}", item))
        else:
            raise TypeError(where)
    struct = msgspec.defstruct("Item", fields, rename={f"f{i}": f"_{i}" for i in range(len(items))})
    astuple = msgspec.structs.astuple
    if optional:
        return struct, lambda o: tuple(None if x is UNSET else x for x in astuple(o))
    return struct, astuple


def _fast_decoder(
    msg_type: type, hints: Mapping[str, Any], fields: list[dataclasses.Field[Any]], general: Callable[[Any], Any]
) -> Callable[[bytes | str], Any] | None:
    """`general` behind a msgspec fast path that gives the same message wherever it answers; None if none fits."""
    if any(not f.init for f in dataclasses.fields(msg_type)):
        return None
    has_optional = False
    direct = True  # msgspec can fill the dataclass itself
    plan: list[tuple[str, Any, _Convert, bool]] = []
    try:
        for f in fields:
            tp = hints[f.name]
            inner = _optional_arg(tp)
            if inner is not None:
                has_optional = True
                # The general path gives None for a missing Optional whatever the default; msgspec the default.
                if f.default is not None or f.default_factory is not _NO_DEFAULT:
                    direct = False
                mirror, conv = _mirror(inner, f"{msg_type.__name__}.{f.name}")
            else:
                mirror, conv = _mirror(tp, f"{msg_type.__name__}.{f.name}")
            if conv is not None:
                direct = False
            plan.append((f.name, mirror, conv, inner is not None))
    except TypeError:
        return None
    # Screening, inlined below: plain ASCII without escapes only (msgspec skips unknown fields without checking
    # their UTF-8, and an escaped key could hide `_nonfinite`), no `_nonfinite`, no deep nesting, and for the
    # direct path no `null` (msgspec takes it for an Optional, the general path refuses it).
    null_check = has_optional and direct
    max_flat, max_brackets = _MAX_FLAT_BYTES, _MAX_BRACKETS

    def unusual(data: bytes) -> bool:
        """True for bytes only the general path may judge (see above)."""
        return (
            not data.isascii()
            or b"\\" in data
            or b"_nonfinite" in data
            or (null_check and b"null" in data)
            or (len(data) > max_flat and data.count(b"[") + data.count(b"{") > max_brackets)
        )

    if direct:
        raw_decode: Callable[[bytes], Any] = msgspec.json.Decoder(msg_type).decode

        def fast_direct(data: bytes | str) -> Any:
            if type(data) is not bytes or unusual(data):
                return general(data)
            try:
                return raw_decode(data)
            except Exception:  # anything msgspec refused: the general path decides (and raises ValueError)
                return general(data)

        return fast_direct
    struct_fields: list[Any] = []
    for (name, mirror, _, optional), f in zip(plan, fields, strict=True):
        if optional or f.default is not _NO_DEFAULT or f.default_factory is not _NO_DEFAULT:
            struct_fields.append((name, mirror | UnsetType, UNSET))  # left out: None or the dataclass default
        else:
            struct_fields.append((name, mirror))
    struct = msgspec.defstruct(f"{msg_type.__name__}Json", struct_fields)
    mirror_decode = msgspec.json.Decoder(struct).decode
    astuple = msgspec.structs.astuple
    steps = [(i, name, conv, optional) for i, (name, _, conv, optional) in enumerate(plan)]

    def fast_mirror(data: bytes | str) -> Any:
        if type(data) is not bytes or unusual(data):  # null_check is False here: it guards the direct decode
            return general(data)
        try:
            values = astuple(mirror_decode(data))
        except Exception:  # anything msgspec refused: the general path decides (and raises ValueError)
            return general(data)
        kwargs: dict[str, Any] = {}
        for i, name, conv, optional in steps:
            v = values[i]
            if v is UNSET:
                if optional:
                    kwargs[name] = None
                continue
            kwargs[name] = v if conv is None else conv(v)
        try:
            return msg_type(**kwargs)
        except Exception:
            return general(data)

    return fast_mirror


_CODECS: dict[type, MessageCodec] = {}


def codec(msg_type: type) -> MessageCodec:
    """The (cached) codec of a message dataclass."""
    c = _CODECS.get(msg_type)
    if c is None:
        c = _CODECS[msg_type] = MessageCodec(msg_type)
    return c


def message_schema(msg_type: type) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12, Foxglove-compatible) of a message dataclass."""
    return codec(msg_type).schema


def schema_name(msg_type: type) -> str:
    """The schema name written to MCAP for a message type, e.g. `roverd.messages.ImuSample`."""
    return codec(msg_type).name


def encode(msg: Any) -> bytes:
    """A message as JSON bytes (non-finite floats in `_nonfinite`)."""
    return codec(type(msg)).encode(msg)


TOPIC_TYPES: dict[str, type] = {spec.name: spec.msg_type for spec in topics.ALL}


def decode(topic: str, data: bytes | str, msg_type: type | None = None) -> Any:
    """The message published on `topic` (type from roverd.topics unless given) from its JSON; ValueError if bad."""
    tp = msg_type if msg_type is not None else TOPIC_TYPES.get(topic)
    if tp is None:
        raise ValueError(f"unknown topic {topic!r}; pass msg_type")
    return codec(tp).decode(data)


def decode_as(msg_type: type[T], data: bytes | str) -> T:
    """A message of `msg_type` from its JSON; ValueError if bad."""
    result: T = codec(msg_type).decode(data)
    return result
