"""`surfpath export FILE.mcap --json OUT.mcap`: the recording with JSON channels.

Tools that cannot read msgpack channels (Foxglove) open the copy: each channel keeps
its key, metadata and JSON Schema; messages are `Message.to_json()` (array bytes in
base64), with the original log and publish times and sequence numbers.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from common import messages as m
from common.cli import command, existing_file
from common.keys import Keys
from common.log import setup_logging
from services.recorder.replay import RecordingReader, decode_recorded
from services.recorder.writer import LIBRARY, PROFILE, schema_bytes, schema_name

log = logging.getLogger(__name__)


def export_json(source: str | Path, out: str | Path, keys: Keys | None = None) -> dict[str, int]:
    """Write `out` with every decodable message of `source` as JSON; returns counts."""
    source, out = Path(source), Path(out)
    if source.resolve() == out.resolve():
        raise ValueError(f"the export would overwrite its source {source}")
    keys = keys or Keys()
    reader = RecordingReader(source)
    counts = {"messages": 0, "rejected": 0}
    started = time.monotonic()
    with open(out, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library=f"{LIBRARY}-export")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for rec in reader:
            try:
                msg = decode_recorded(rec, keys)
            except m.MessageError as exc:
                counts["rejected"] += 1
                log.warning("%s: message %d not exported: %s", rec.key, rec.sequence, exc)
                continue
            cls = type(msg)
            if cls.TYPE not in schemas:
                schemas[cls.TYPE] = writer.register_schema(schema_name(cls), "jsonschema",
                                                           schema_bytes(cls))
            if rec.key not in channels:
                channels[rec.key] = writer.register_channel(
                    rec.key, "json", schemas[cls.TYPE],
                    metadata={"message_type": cls.TYPE, "version": str(cls.VERSION)})
            writer.add_message(channels[rec.key], log_time=rec.log_time_ns,
                               data=json.dumps(msg.to_json()).encode(),
                               publish_time=rec.publish_time_ns, sequence=rec.sequence)
            counts["messages"] += 1
        writer.finish()
    if reader.truncated:
        log.warning("%s is truncated (%s): exported up to its last complete chunk", source,
                    reader.truncation_reason)
    counts["truncated"] = int(reader.truncated)
    log.info("exported %d messages (%d rejected) to %s in %.1f s", counts["messages"],
             counts["rejected"], out, time.monotonic() - started)
    return counts


@command("surfpath export", errors=(ValueError, OSError))
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="surfpath export", description=__doc__)
    parser.add_argument("file", type=Path, help="MCAP recording (msgpack channels)")
    parser.add_argument("--json", type=Path, required=True, metavar="OUT.mcap",
                        help="where to write the JSON-channel copy")
    parser.add_argument("--prefix", default="surfpath", help="key prefix of the recording")
    args = parser.parse_args(argv)
    setup_logging("export")
    counts = export_json(existing_file(args.file), args.json, Keys(args.prefix))
    print(f"exported {counts['messages']} messages to {args.json}"
          + (f", {counts['rejected']} rejected" if counts["rejected"] else "")
          + (" (source truncated)" if counts["truncated"] else ""))
    return 0
