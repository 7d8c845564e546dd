"""Message <-> bytes, in one place, so the encoding could be swapped without touching a stage.

Messages are the frozen dataclasses of ``schemas``. Each maps to a protobuf message: the Foxglove
well-known schemas where ``PROTO_NAME`` starts with ``foxglove.`` (images and poses, which Foxglove and
rerun show natively), and descriptors built here from the dataclass itself for our own ``pipeline.*``
messages, so the dataclass is the one definition. The schema record written into a recording holds the
complete ``FileDescriptorSet``, so any protobuf reader decodes our files without our code.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import typing
from dataclasses import dataclass
from functools import cache
from typing import Any
from collections.abc import Callable

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from google.protobuf.descriptor import Descriptor, FieldDescriptor, FileDescriptor
from google.protobuf.message import DecodeError, Message

SCHEMA_ENCODING = "protobuf"
MESSAGE_ENCODING = "protobuf"
_NS = 1_000_000_000


@dataclass(frozen=True)
class SchemaDef:
    """What a recording's schema record holds for one message type."""

    name: str
    encoding: str
    data: bytes


class CodecError(ValueError):
    """A message could not be encoded or decoded."""


# --- descriptors --------------------------------------------------------------------------------

_SCALARS: dict[Any, int] = {
    float: FieldDescriptor.TYPE_DOUBLE,
    int: FieldDescriptor.TYPE_INT64,
    bool: FieldDescriptor.TYPE_BOOL,
    str: FieldDescriptor.TYPE_STRING,
    bytes: FieldDescriptor.TYPE_BYTES,
}
# The default pool already holds google/protobuf/timestamp.proto, so our Timestamp fields use the very
# class of ``timestamp_pb2`` (a private pool would make a second, incompatible Timestamp class).
_OWN_POOL = descriptor_pool.Default()


@cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _element_type(hint: Any) -> tuple[Any, bool]:
    """(element type, repeated?) of a field's type hint."""
    origin = typing.get_origin(hint)
    if origin in (tuple, list):
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        return args[0], True
    return hint, False


def _own_file(cls: type) -> FileDescriptor:
    """Build (once) the proto file for one of our own dataclasses and the dataclasses it nests."""
    name: str = cls.PROTO_NAME
    package, _, _ = name.rpartition(".")
    file_name = name.replace(".", "/") + ".proto"
    try:
        return _OWN_POOL.FindFileByName(file_name)
    except KeyError:
        pass
    fdp = descriptor_pb2.FileDescriptorProto(name=file_name, package=package, syntax="proto3")
    seen: list[type] = []

    def add_message(c: type) -> None:
        if c in seen:
            return
        seen.append(c)
        mdp = fdp.message_type.add(name=c.PROTO_NAME.rpartition(".")[2])
        hints = _hints(c)
        for number, f in enumerate(dataclasses.fields(c), start=1):
            elem, repeated = _element_type(hints[f.name])
            fd = mdp.field.add(name=f.name, number=number)
            fd.label = FieldDescriptor.LABEL_REPEATED if repeated else FieldDescriptor.LABEL_OPTIONAL
            if f.name == "timestamp" and elem is int and not repeated:
                fd.type = FieldDescriptor.TYPE_MESSAGE
                fd.type_name = ".google.protobuf.Timestamp"
                if "google/protobuf/timestamp.proto" not in fdp.dependency:
                    fdp.dependency.append("google/protobuf/timestamp.proto")
            elif elem in _SCALARS:
                fd.type = _SCALARS[elem]
            elif dataclasses.is_dataclass(elem):
                if not elem.PROTO_NAME.startswith(package + "."):
                    raise CodecError(f"{name}: nested type {elem.PROTO_NAME} must be in package {package}")
                fd.type = FieldDescriptor.TYPE_MESSAGE
                fd.type_name = "." + elem.PROTO_NAME
                add_message(elem)
            else:
                raise CodecError(f"{name}.{f.name}: unsupported field type {hints[f.name]!r}")

    add_message(cls)
    _OWN_POOL.Add(fdp)
    return _OWN_POOL.FindFileByName(file_name)


@cache
def message_class(cls: type) -> type[Message]:
    """The protobuf class a schema dataclass encodes to."""
    name: str = cls.PROTO_NAME
    if name.startswith("foxglove."):
        short = name.rpartition(".")[2]
        module = importlib.import_module(f"foxglove_schemas_protobuf.{short}_pb2")
        return getattr(module, short)
    _own_file(cls)
    return message_factory.GetMessageClass(_OWN_POOL.FindMessageTypeByName(name))


def _file_set(desc: Descriptor) -> descriptor_pb2.FileDescriptorSet:
    fds = descriptor_pb2.FileDescriptorSet()
    done: set[str] = set()

    def visit(fd: FileDescriptor) -> None:
        if fd.name in done:
            return
        done.add(fd.name)
        for dep in fd.dependencies:
            visit(dep)
        fd.CopyToProto(fds.file.add())

    visit(desc.file)
    return fds


@cache
def schema_for(cls: type) -> SchemaDef:
    """The schema record for a dataclass: its protobuf full name and complete FileDescriptorSet."""
    desc = message_class(cls).DESCRIPTOR
    return SchemaDef(desc.full_name, SCHEMA_ENCODING, _file_set(desc).SerializeToString(deterministic=True))


def proto_text(cls: type) -> str:
    """Readable ``.proto`` source of one of our own messages (written to ``schemas/proto/``)."""
    fdp = descriptor_pb2.FileDescriptorProto()
    message_class(cls).DESCRIPTOR.file.CopyToProto(fdp)
    labels = {FieldDescriptor.LABEL_REPEATED: "repeated "}
    names = {v: k for k, v in vars(FieldDescriptor).items() if k.startswith("TYPE_")}
    lines = ['syntax = "proto3";', ""]
    lines += [f'import "{d}";' for d in fdp.dependency] + ([""] if fdp.dependency else [])
    lines += [f"package {fdp.package};", ""]
    for m in fdp.message_type:
        lines.append(f"message {m.name} {{")
        for f in m.field:
            if f.type == FieldDescriptor.TYPE_MESSAGE:
                type_name = f.type_name.lstrip(".")
            else:
                type_name = names[f.type][5:].lower()
            lines.append(f"  {labels.get(f.label, '')}{type_name} {f.name} = {f.number};")
        lines += ["}", ""]
    return "\n".join(lines)


# --- values ---------------------------------------------------------------------------------------


_PLAIN, _TIMESTAMP, _MESSAGE = 0, 1, 2


@functools.cache
def _plan(cls: type, pb_cls: type[Message]) -> tuple[tuple[str, int, Any], ...]:
    """How each field of ``cls`` goes into ``pb_cls``, worked out once per type: looking fields and
    descriptors up on every message cost ~0.2 ms a message, a tenth of a learned frame's budget."""
    fields = pb_cls.DESCRIPTOR.fields_by_name
    plan = []
    for f in dataclasses.fields(cls):
        fd = fields.get(f.name)
        if fd is None:
            raise CodecError(f"{pb_cls.DESCRIPTOR.full_name} has no field {f.name!r}")
        if fd.message_type is not None and fd.message_type.full_name == "google.protobuf.Timestamp":
            plan.append((f.name, _TIMESTAMP, None))
        elif fd.message_type is not None:
            plan.append((f.name, _MESSAGE, message_factory.GetMessageClass(fd.message_type)))
        else:
            plan.append((f.name, _PLAIN, None))
    return tuple(plan)


def _to_proto(msg: Any, pb_cls: type[Message]) -> Message:
    kwargs: dict[str, Any] = {}
    for name, kind, sub in _plan(type(msg), pb_cls):
        value = getattr(msg, name)
        if kind == _TIMESTAMP:
            seconds, nanos = divmod(int(value), _NS)
            kwargs[name] = timestamp_pb2.Timestamp(seconds=seconds, nanos=nanos)
        elif kind == _MESSAGE and dataclasses.is_dataclass(value):
            kwargs[name] = _to_proto(value, sub)
        else:
            kwargs[name] = value
    return pb_cls(**kwargs)


def encode(msg: Any) -> bytes:
    """Serialize a schema dataclass deterministically (same value, same bytes)."""
    try:
        return _to_proto(msg, message_class(type(msg))).SerializeToString(deterministic=True)
    except (TypeError, ValueError) as exc:
        raise CodecError(f"cannot encode {type(msg).__name__}: {exc}") from None


def _is_timestamp(value: Any) -> bool:
    # Decoders built from a file's own schema have their own Timestamp class: compare by name.
    desc = getattr(value, "DESCRIPTOR", None)
    return desc is not None and desc.full_name == "google.protobuf.Timestamp"


def from_proto(cls: type, pb: Message) -> Any:
    """Map a decoded protobuf message onto a schema dataclass (fields matched by name)."""
    hints = _hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if not hasattr(pb, f.name):
            continue
        value = getattr(pb, f.name)
        elem, repeated = _element_type(hints[f.name])
        if _is_timestamp(value):
            kwargs[f.name] = value.seconds * _NS + value.nanos
        elif dataclasses.is_dataclass(elem):
            kwargs[f.name] = from_proto(elem, value)
        elif repeated:
            kwargs[f.name] = tuple(value)
        else:
            kwargs[f.name] = value
    return cls(**kwargs)


def decoder_for(schema_name: str, schema_encoding: str, schema_data: bytes) -> Callable[[bytes], Message]:
    """A function decoding one channel's message bytes, built from the file's own schema record."""
    if schema_encoding != SCHEMA_ENCODING:
        raise CodecError(f"schema {schema_name!r} is {schema_encoding or 'schemaless'}, not protobuf")
    pool = descriptor_pool.DescriptorPool()
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    by_name = {f.name: f for f in fds.file}

    def add(name: str) -> None:
        fdp = by_name.pop(name, None)
        if fdp is None:
            return
        for dep in fdp.dependency:
            add(dep)
        pool.Add(fdp)

    while by_name:
        add(next(iter(by_name)))
    pb_cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))

    def decode(data: bytes) -> Message:
        try:
            return pb_cls.FromString(data)
        except DecodeError as exc:
            raise CodecError(f"corrupt {schema_name} message: {exc}") from None

    return decode


def flatten(pb: Message, arrays: bool = False, prefix: str = "") -> dict[str, Any]:
    """Scalar fields of a decoded message under dotted names (``pose.position.x``).

    Timestamps become seconds (float). Repeated fields and bytes are left out unless ``arrays`` is set,
    in which case they appear as one value each (lists, or byte counts for bytes).
    """
    out: dict[str, Any] = {}
    for fd in pb.DESCRIPTOR.fields:
        key = prefix + fd.name
        value = getattr(pb, fd.name)
        if fd.is_repeated:
            if arrays:
                if fd.message_type is not None:
                    out[key] = [flatten(v, arrays=True) for v in value]
                else:
                    out[key] = list(value)
        elif fd.message_type is not None:
            if fd.message_type.full_name == "google.protobuf.Timestamp":
                out[key] = value.seconds + value.nanos * 1e-9
            else:
                out.update(flatten(value, arrays, key + "."))
        elif fd.type == FieldDescriptor.TYPE_BYTES:
            if arrays:
                out[key + ".bytes"] = len(value)
        else:
            out[key] = value
    return out
