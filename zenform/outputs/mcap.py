"""run.mcap: every message of a run, as JSON, for Foxglove and the mcap CLI.

One JSON Schema per message kind (built from the wire's message classes, so
it follows the wire), one channel per key family: the key with the namespace
taken off and robot ids and cell indices written as `*` (``robot/*/odom``,
``cell/*/*/robot/*/pose``, ``world/control``). A message is the decoded wire
message as an object, header first (docs/wire.md): its log time is when the
recorder heard it, its publish time the sender's t_wall.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import fields
from pathlib import Path
from typing import Any

from mcap.writer import Writer

from zenform.transport.wire import KINDS, WIRE_VERSION, DropCounter, Keys, safe_decode

# annotation of a message field -> its JSON Schema type
_JSON_TYPES = {
    "int": {"type": "integer"},
    "float": {"type": "number"},
    "float | None": {"type": "number"},
    "bool": {"type": "boolean"},
    "str": {"type": "string"},
}


def _field_schema(annotation: str) -> dict[str, Any]:
    if annotation in _JSON_TYPES:
        return dict(_JSON_TYPES[annotation])
    if annotation.startswith("dict"):
        return {"type": "object", "additionalProperties": {"type": ["boolean", "number", "string"]}}
    if annotation.startswith("tuple"):  # obstacles: [[x, y, r, R], ...]
        item = {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4}
        return {"type": "array", "items": item}
    raise ValueError(f"message field annotation {annotation!r}: no JSON Schema type for it")


def kind_schema(kind: int) -> dict[str, Any]:
    """The JSON Schema of one message kind, fields in wire order."""
    cls = KINDS[kind]
    props: dict[str, Any] = {
        "version": {"type": "integer", "const": WIRE_VERSION},
        "kind": {"type": "integer", "const": kind},
    }
    for f in fields(cls):
        props[f.name] = _field_schema(str(f.type))
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"zenform.{cls.__name__}",
        "type": "object",
        "properties": props,
        "required": list(props),
    }


def key_family(keys: Keys, key: str) -> str:
    """The channel topic of a key: namespace off, robot ids and cell indices as `*`."""
    rest = key[len(keys.namespace) + 1 :] if key.startswith(keys.namespace + "/") else key
    parts = rest.split("/")
    out = []
    for n, p in enumerate(parts):
        after_robot = n > 0 and parts[n - 1] == "robot"
        in_cell = parts[0] == "cell" and n in (1, 2)
        out.append("*" if after_robot or in_cell else p)
    return "/".join(out)


def _jsonable(msg: Any) -> dict[str, Any]:
    out: dict[str, Any] = {"version": WIRE_VERSION, "kind": msg.KIND}
    for f in fields(msg):
        v = getattr(msg, f.name)
        out[f.name] = [list(o) for o in v] if isinstance(v, tuple) else v
    return out


class McapRecorder:
    """Writes the messages it hears (`on_sample`, any thread) to `path`; `close()` ends it.

    A payload that is no valid wire message is not written but counted in
    `drops` (by reason), as every receiver of the run does.
    """

    def __init__(self, path: str | Path, keys: Keys) -> None:
        self.keys = keys
        self.path = Path(path)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="zenform")
        self._lock = threading.Lock()
        self._schemas: dict[int, int] = {}
        self._channels: dict[tuple[str, int], int] = {}
        self._seq = 0
        self.drops = DropCounter()
        self.closed = False

    def _channel(self, topic: str, kind: int) -> int:
        sid = self._schemas.get(kind)
        if sid is None:
            data = json.dumps(kind_schema(kind)).encode()
            sid = self._writer.register_schema(
                f"zenform.{KINDS[kind].__name__}", "jsonschema", data
            )
            self._schemas[kind] = sid
        cid = self._channels.get((topic, kind))
        if cid is None:
            cid = self._writer.register_channel(topic, "json", sid)
            self._channels[(topic, kind)] = cid
        return cid

    def on_sample(self, key: str, payload: bytes) -> None:
        now = time.time_ns()
        kind = _kind_tag(payload)
        cls = KINDS.get(kind) if kind is not None else None
        if cls is None:
            self.drops.count("kind")
            return
        msg = safe_decode(payload, cls, key, self.drops)
        if msg is None:
            return
        data = json.dumps(_jsonable(msg)).encode()
        publish = int(msg.t_wall * 1e9) if msg.t_wall is not None and msg.t_wall > 0 else now
        with self._lock:
            if self.closed:
                return
            cid = self._channel(key_family(self.keys, key), cls.KIND)
            self._seq += 1
            self._writer.add_message(cid, now, data, publish, self._seq)

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._writer.finish()
            self._file.close()


def _kind_tag(payload: bytes) -> int | None:
    """The kind integer of a wire payload (its second msgpack element), without decoding it."""
    # fixarray header, then the version (positive fixint), then the kind (positive fixint)
    if len(payload) >= 3 and 0x90 <= payload[0] <= 0x9F and payload[1] < 0x80 and payload[2] < 0x80:
        return payload[2]
    return None
