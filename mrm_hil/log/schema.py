"""Declarative log records and the protobuf message classes built from them at run time.

A :class:`RecordType` is a named, ordered tuple of :class:`Field`. From it this module builds a
proto3 ``FileDescriptorProto`` (package ``mrm_hil``), loads it into a private
``DescriptorPool`` and makes a message class. The MCAP schema of a channel is encoding
``"protobuf"``, name ``"mrm_hil.<RecordType.name>"`` and data = a serialized
``FileDescriptorSet`` holding that one file: this is what Foxglove and the mcap protobuf readers
expect, and it needs no ``.proto`` file or generated code on the reading side.

Protobuf has no units: units and field docs travel in the session metadata record as JSON (see
:func:`fields_json` and :func:`units_json`), and the reader exposes them.

Values of a record are given as a tuple in field order (the fast path); repeated fields as a
tuple or list; NaN and +-inf are legal doubles (protobuf carries IEEE doubles bit-exactly).
Field names are kept as written (snake_case), so Foxglove message paths read like
``/cycle.q_rad[0]``.
"""

from __future__ import annotations

import json
import keyword
import re
from dataclasses import dataclass, field as dc_field
from typing import Any, Literal, get_args

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from mrm_hil.errors import LogError

__all__ = [
    "Kind",
    "Field",
    "RecordType",
    "PACKAGE",
    "message_class",
    "file_descriptor_set",
    "schema_name",
    "fields_json",
    "units_json",
    "record_type_from_json",
]

PACKAGE = "mrm_hil"

Kind = Literal["double", "int64", "uint64", "uint32", "bool", "string", "bytes"]
_KINDS: tuple[str, ...] = get_args(Kind)

_FDP = descriptor_pb2.FieldDescriptorProto
_PROTO_TYPE = {
    "double": _FDP.TYPE_DOUBLE,
    "int64": _FDP.TYPE_INT64,
    "uint64": _FDP.TYPE_UINT64,
    "uint32": _FDP.TYPE_UINT32,
    "bool": _FDP.TYPE_BOOL,
    "string": _FDP.TYPE_STRING,
    "bytes": _FDP.TYPE_BYTES,
}

_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_MESSAGE_NAME = re.compile(r"^[A-Z][A-Za-z0-9]*$")


@dataclass(frozen=True, slots=True)
class Field:
    """One field of a log record.

    name: snake_case identifier, with the unit in the name where there is one (``q_rad``).
    kind: the protobuf scalar type.
    repeated: a list of values (per joint, per axis); a repeated double is packed on the wire.
    unit: SI unit text for the header of exports and plots ("rad", "N*m"); "" for none.
    doc: one line saying what the value is.
    size: expected length of a repeated field (e.g. the number of joints); 0 = any length.
        The writer rejects (counts, reports) a record whose repeated field has another length.
    """

    name: str
    kind: Kind
    repeated: bool = False
    unit: str = ""
    doc: str = ""
    size: int = dc_field(default=0, kw_only=True)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _IDENT.match(self.name) or keyword.iskeyword(self.name):
            raise LogError(f"log field name {self.name!r} is not an identifier (letters, digits, _)")
        if self.kind not in _KINDS:
            raise LogError(f"log field {self.name!r}: kind {self.kind!r} is not one of {', '.join(_KINDS)}")
        if not isinstance(self.repeated, bool):
            raise LogError(f"log field {self.name!r}: repeated must be a bool, got {self.repeated!r}")
        if not isinstance(self.unit, str) or not isinstance(self.doc, str):
            raise LogError(f"log field {self.name!r}: unit and doc must be strings")
        if not isinstance(self.size, int) or isinstance(self.size, bool) or self.size < 0:
            raise LogError(f"log field {self.name!r}: size must be an int >= 0, got {self.size!r}")
        if self.size and not self.repeated:
            raise LogError(f"log field {self.name!r}: size={self.size} given for a non-repeated field")


@dataclass(frozen=True, slots=True)
class RecordType:
    """A named record: the message name (CamelCase, e.g. "Cycle") and its fields in order."""

    name: str
    fields: tuple[Field, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _MESSAGE_NAME.match(self.name):
            raise LogError(f"log record name {self.name!r} must be CamelCase letters and digits")
        if not isinstance(self.fields, tuple) or not all(isinstance(f, Field) for f in self.fields):
            raise LogError(f"log record {self.name}: fields must be a tuple of Field")
        if not self.fields:
            raise LogError(f"log record {self.name}: has no fields")
        seen: set[str] = set()
        for f in self.fields:
            if f.name in seen:
                raise LogError(f"log record {self.name}: field {f.name!r} declared twice")
            seen.add(f.name)

    @property
    def full_name(self) -> str:
        """The protobuf full name, also the MCAP schema name: ``mrm_hil.<name>``."""
        return f"{PACKAGE}.{self.name}"

    @property
    def field_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    def field(self, name: str) -> Field:
        for f in self.fields:
            if f.name == name:
                return f
        raise LogError(f"log record {self.name} has no field {name!r}")


def schema_name(rt: RecordType) -> str:
    return rt.full_name


def _file_descriptor(rt: RecordType) -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(
        name=f"{PACKAGE}/{rt.name}.proto", package=PACKAGE, syntax="proto3"
    )
    msg = fdp.message_type.add(name=rt.name)
    for number, f in enumerate(rt.fields, start=1):
        msg.field.add(
            name=f.name,
            number=number,
            type=_PROTO_TYPE[f.kind],
            label=_FDP.LABEL_REPEATED if f.repeated else _FDP.LABEL_OPTIONAL,
            json_name=f.name,  # keep snake_case in JSON views too
        )
    return fdp


def file_descriptor_set(rt: RecordType) -> bytes:
    """The MCAP schema data: a serialized FileDescriptorSet with the record's one file."""
    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.append(_file_descriptor(rt))
    return fds.SerializeToString()


_CLASS_CACHE: dict[RecordType, type] = {}


def message_class(rt: RecordType) -> type:
    """The protobuf message class of a record type (cached; one private pool per type, so that
    two sessions' different "Cycle" records never clash)."""
    cls = _CLASS_CACHE.get(rt)
    if cls is None:
        pool = descriptor_pool.DescriptorPool()
        try:
            pool.Add(_file_descriptor(rt))
            cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(rt.full_name))
        except Exception as e:  # protobuf raises TypeError/KeyError on a bad descriptor
            raise LogError(f"log record {rt.name}: protobuf rejects its descriptor: {e}") from e
        _CLASS_CACHE[rt] = cls
    return cls


def fields_json(record_types: dict[str, RecordType]) -> str:
    """Full declarative description of every topic's record (for the session metadata)."""
    out: dict[str, Any] = {}
    for topic, rt in record_types.items():
        out[topic] = {
            "name": rt.name,
            "fields": [
                {
                    "name": f.name,
                    "kind": f.kind,
                    "repeated": f.repeated,
                    "size": f.size,
                    "unit": f.unit,
                    "doc": f.doc,
                }
                for f in rt.fields
            ],
        }
    return json.dumps(out, separators=(",", ":"), sort_keys=False)


def units_json(record_types: dict[str, RecordType]) -> str:
    """JSON map topic -> {field: unit} (fields without a unit left out)."""
    return json.dumps(
        {topic: {f.name: f.unit for f in rt.fields if f.unit} for topic, rt in record_types.items()},
        separators=(",", ":"),
    )


def record_type_from_json(obj: dict[str, Any]) -> RecordType:
    """Inverse of one entry of :func:`fields_json`."""
    return RecordType(
        name=obj["name"],
        fields=tuple(
            Field(
                name=f["name"],
                kind=f["kind"],
                repeated=bool(f.get("repeated", False)),
                unit=f.get("unit", ""),
                doc=f.get("doc", ""),
                size=int(f.get("size", 0)),
            )
            for f in obj["fields"]
        ),
    )
