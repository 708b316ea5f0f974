"""Protobuf message classes for the WOD-E2E fields we read, built from ``e2e_subset.proto`` without protoc.

The ``.proto`` beside this module is the single source of truth: a small parser (messages with
``optional|repeated <type> <name> = <number> [packed = true];`` fields, the only constructs it uses) turns it
into a ``FileDescriptorProto`` that protobuf's runtime compiles into classes. Enums are declared as int32, which
is wire-compatible with the real enum fields.
"""

from __future__ import annotations

import re
from pathlib import Path

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PROTO_FILE = Path(__file__).with_name("e2e_subset.proto")
_SCALARS = {
    "double": descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
    "float": descriptor_pb2.FieldDescriptorProto.TYPE_FLOAT,
    "int32": descriptor_pb2.FieldDescriptorProto.TYPE_INT32,
    "int64": descriptor_pb2.FieldDescriptorProto.TYPE_INT64,
    "bool": descriptor_pb2.FieldDescriptorProto.TYPE_BOOL,
    "string": descriptor_pb2.FieldDescriptorProto.TYPE_STRING,
    "bytes": descriptor_pb2.FieldDescriptorProto.TYPE_BYTES,
}
_FIELD = re.compile(r"^\s*(optional|repeated)\s+(\w+)\s+(\w+)\s*=\s*(\d+)\s*(\[\s*packed\s*=\s*true\s*\])?\s*;")
_MESSAGE = re.compile(r"^\s*message\s+(\w+)\s*\{")


def parse_proto(text: str) -> list[tuple[str, list[tuple[str, str, str, int, bool]]]]:
    """[(message, [(label, type, name, number, packed)])] from the subset grammar."""
    messages, current = [], None
    for raw in text.splitlines():
        line = raw.split("//", 1)[0]
        if m := _MESSAGE.match(line):
            current = (m.group(1), [])
            messages.append(current)
        elif m := _FIELD.match(line):
            if current is None:
                raise ValueError(f"field outside a message: {raw!r}")
            current[1].append((m.group(1), m.group(2), m.group(3), int(m.group(4)), bool(m.group(5))))
    return messages


def _build() -> dict[str, type]:
    text = PROTO_FILE.read_text()
    package = re.search(r"^package\s+([\w.]+);", text, re.M).group(1)
    fp = descriptor_pb2.FileDescriptorProto(name="dial_trl_e2e_subset.proto", package=package, syntax="proto2")
    parsed = parse_proto(text)
    names = {m for m, _ in parsed}
    for msg, fields in parsed:
        mp = fp.message_type.add(name=msg)
        for label, typ, name, number, packed in fields:
            f = mp.field.add(name=name, number=number)
            f.label = (
                descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED
                if label == "repeated"
                else descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL
            )
            if typ in _SCALARS:
                f.type = _SCALARS[typ]
            elif typ in names:
                f.type = descriptor_pb2.FieldDescriptorProto.TYPE_MESSAGE
                f.type_name = f".{package}.{typ}"
            else:
                raise ValueError(f"unknown type {typ!r} in {PROTO_FILE}")
            if packed:
                f.options.packed = True
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fp)
    return {msg: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{package}.{msg}")) for msg, _ in parsed}


MESSAGES = _build()
E2EDFrame = MESSAGES["E2EDFrame"]
EgoTrajectoryStates = MESSAGES["EgoTrajectoryStates"]
E2EDChallengeSubmission = MESSAGES["E2EDChallengeSubmission"]
CAMERA_NAMES = {
    "FRONT": 1,
    "FRONT_LEFT": 2,
    "FRONT_RIGHT": 3,
    "SIDE_LEFT": 4,
    "SIDE_RIGHT": 5,
    "REAR_LEFT": 6,
    "REAR": 7,
    "REAR_RIGHT": 8,
}
E2ED_SUBMISSION = 1
