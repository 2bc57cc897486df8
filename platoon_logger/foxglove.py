"""Export a run's MCAP for Foxglove: the same messages as JSON, one JSON schema per channel.

Foxglove decodes JSON (with a ``jsonschema`` schema), protobuf, flatbuffers and ROS formats,
not msgpack, so the export transcodes every message that decodes (a state's bytes to a list of
numbers); the ones that do not (a hostile sender's bytes) are counted and left out. The
logger's own marks, JSON already, go as they are.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

from mcap.writer import CompressionType, Writer

from platoon.deploy.wire import JSON_SCHEMAS, Keys, LogDecoder, WireError, json_form, message_kind
from platoon_logger.mcap_log import LOGGER_MARKS, Record

__all__ = ["export_foxglove"]


def export_foxglove(records: Iterable[Record], keys: Keys, path: str | Path) -> tuple[int, int]:
    """Write ``records`` as JSON messages to a new MCAP at ``path``; returns (written, skipped)."""
    written = skipped = 0
    decoder = LogDecoder(keys)
    schemas: dict[str, int] = {}
    channels: dict[str, int] = {}
    with open(path, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="", library="platoon-export")
        for record in records:
            if record.topic.startswith(LOGGER_MARKS):
                schema, payload = 0, record.data  # the logger's own marks: JSON already, no schema
            else:
                try:
                    decoder(record.topic, record.data)  # the same checks as every receiver
                    kind = message_kind(keys, record.topic)
                except WireError:
                    skipped += 1
                    continue
                if kind not in schemas:
                    schemas[kind] = writer.register_schema(
                        name=f"platoon.{kind}",
                        encoding="jsonschema",
                        data=json.dumps(JSON_SCHEMAS[kind]).encode(),
                    )
                schema, payload = schemas[kind], json.dumps(json_form(record.data)).encode()
            if record.topic not in channels:
                channels[record.topic] = writer.register_channel(record.topic, "json", schema)
            writer.add_message(
                channels[record.topic], record.log_time, payload, record.sent_time, sequence=written
            )
            written += 1
        writer.finish()
    return written, skipped
