"""MCAP files of bus traffic: one channel per key, msgpack messages, JSON Schemas.

`McapRecorder` needs no bus: hand it (key, payload, publish time) and it keeps the
current file, its channels and per-channel sequence numbers. Chunks are compressed
(zstd or lz4) and closed at least every `flush_interval_s`, so a killed recorder loses
only the open chunk; `close()` writes the summary and index. Files are named by the
date and time they were opened and rotated by size or duration.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import IO, Callable

from mcap.writer import CompressionType, Writer

from common import messages as m
from common.config import RecorderConfig
from common.keys import Keys

log = logging.getLogger(__name__)

PROFILE = "surfpath"
LIBRARY = "surfpath-recorder"
COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
               "none": CompressionType.NONE}


class RecorderError(OSError):
    """A recording file could not be opened or written."""


def schema_bytes(cls: type[m.Message]) -> bytes:
    return json.dumps(cls.json_schema(), sort_keys=True).encode()


def schema_name(cls: type[m.Message]) -> str:
    return f"surfpath.{cls.TYPE}"


@dataclass
class FileStats:
    path: Path
    messages: int = 0
    payload_bytes: int = 0  # uncompressed message bytes
    opened_monotonic: float = field(default_factory=time.monotonic)


@dataclass
class RecorderStats:
    messages: int = 0
    payload_bytes: int = 0
    files: list[Path] = field(default_factory=list)
    skipped_keys: set[str] = field(default_factory=set)
    lost_to_errors: int = 0


class McapRecorder:
    """Writes bus messages to rotating MCAP files in `directory`; thread safe."""

    def __init__(self, directory: str | Path, keys: Keys, *, compression: str = "zstd",
                 chunk_size: int = 1 << 20, flush_interval_s: float = 0.5,
                 rotate_mb: float = 2048.0, rotate_s: float = 0.0,
                 clock_ns: Callable[[], int] = time.time_ns):
        if compression not in COMPRESSION:
            raise ValueError(f"recorder.compression: {compression!r} is not one of "
                             f"{', '.join(COMPRESSION)}")
        self.directory = Path(directory)
        self.keys = keys
        self.compression = compression
        self.chunk_size = chunk_size
        self.flush_interval_s = flush_interval_s
        self.rotate_bytes = int(rotate_mb * 1e6)
        self.rotate_s = rotate_s
        self.stats = RecorderStats()
        self._clock_ns = clock_ns
        self._lock = threading.Lock()
        self._stream: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._file: FileStats | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._unflushed = 0
        self._unflushed_bytes = 0
        self._last_flush = time.monotonic()

    @classmethod
    def from_config(cls, config: RecorderConfig, keys: Keys) -> McapRecorder:
        return cls(config.directory, keys, compression=config.compression,
                   chunk_size=config.chunk_size, flush_interval_s=config.flush_interval_s,
                   rotate_mb=config.rotate_mb, rotate_s=config.rotate_s)

    @property
    def current_path(self) -> Path | None:
        return self._file.path if self._file else None

    def write(self, key: str, payload: bytes, publish_time_ns: int | None = None) -> bool:
        """Record one payload; False when the key carries no surfpath message type.

        Raises RecorderError when the file cannot be opened or written; the recorder then
        drops that file and opens a new one on the next write.
        """
        cls = self.keys.message_type(key)
        if cls is None:
            self.stats.skipped_keys.add(key)
            return False
        with self._lock:
            try:
                if self._writer is not None and self._age_due():
                    self._finish()
                if self._writer is None:
                    self._open()
                channel = self._channel(key, cls)
                # Log time is taken under the lock so the file is in log-time order.
                log_time = self._clock_ns()
                seq = self._sequence[key] = self._sequence.get(key, 0) + 1
                self._writer.add_message(channel, log_time=log_time, data=payload,
                                         publish_time=publish_time_ns or log_time, sequence=seq)
                self._file.messages += 1
                self._file.payload_bytes += len(payload)
                self.stats.messages += 1
                self.stats.payload_bytes += len(payload)
                self._unflushed += 1
                self._unflushed_bytes += len(payload)
                self._flush_if_due()
                if self._stream.tell() + self._unflushed_bytes >= self.rotate_bytes:
                    self._finish()
            except OSError as exc:
                self.stats.lost_to_errors += self._unflushed or 1
                self._abandon()
                raise RecorderError(f"cannot write recording in {self.directory}: {exc}") from exc
        return True

    def flush_if_due(self) -> None:
        """Close the open chunk when it is older than the flush interval (a timer calls it)."""
        with self._lock:
            try:
                self._flush_if_due()
            except OSError as exc:
                self.stats.lost_to_errors += self._unflushed
                self._abandon()
                raise RecorderError(f"cannot write recording in {self.directory}: {exc}") from exc

    def close(self) -> None:
        """Finish the open file: last chunk, summary, index, footer."""
        with self._lock:
            try:
                self._finish()
            except OSError as exc:
                self._abandon()
                raise RecorderError(f"cannot finish recording in {self.directory}: {exc}") from exc

    # -- internals, called with the lock held

    def _open(self) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        path = self.directory / f"surfpath-{stamp}.mcap"
        n = 1
        while path.exists():
            path = self.directory / f"surfpath-{stamp}-{n}.mcap"
            n += 1
        stream = open(path, "xb")
        # Chunks are closed here (by size or age), so the open chunk's size is known.
        writer = Writer(stream, chunk_size=1 << 62, compression=COMPRESSION[self.compression])
        writer.start(profile=PROFILE, library=LIBRARY)
        self._stream, self._writer, self._file = stream, writer, FileStats(path)
        self._schemas.clear()
        self._channels.clear()
        self._sequence.clear()
        self._last_flush = time.monotonic()
        self.stats.files.append(path)
        log.info("recording to %s", path)

    def _channel(self, key: str, cls: type[m.Message]) -> int:
        channel = self._channels.get(key)
        if channel is None:
            schema = self._schemas.get(cls.TYPE)
            if schema is None:
                schema = self._schemas[cls.TYPE] = self._writer.register_schema(
                    schema_name(cls), "jsonschema", schema_bytes(cls))
            channel = self._channels[key] = self._writer.register_channel(
                key, "msgpack", schema,
                metadata={"message_type": cls.TYPE, "version": str(cls.VERSION),
                          "prefix": self.keys.prefix})
        return channel

    def _flush_if_due(self) -> None:
        if self._writer is None or not self._unflushed:
            return
        if (self._unflushed_bytes >= self.chunk_size
                or time.monotonic() - self._last_flush >= self.flush_interval_s):
            self._writer.flush()
            self._unflushed = self._unflushed_bytes = 0
            self._last_flush = time.monotonic()

    def _age_due(self) -> bool:
        return self.rotate_s > 0 and time.monotonic() - self._file.opened_monotonic >= self.rotate_s

    def _finish(self) -> None:
        if self._writer is None:
            return
        self._writer.finish()
        self._stream.flush()
        self._stream.close()
        log.info("closed %s: %d messages, %.1f MB of payload", self._file.path,
                 self._file.messages, self._file.payload_bytes / 1e6)
        self._writer = self._stream = self._file = None
        self._unflushed = self._unflushed_bytes = 0

    def _abandon(self) -> None:
        """Drop a file that failed; what reached the disk stays readable as truncated."""
        if self._stream is not None:
            try:
                self._stream.close()
            except OSError:
                log.debug("closing a failed recording also failed", exc_info=True)
        self._writer = self._stream = self._file = None
        self._unflushed = self._unflushed_bytes = 0
