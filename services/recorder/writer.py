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
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from mcap.writer import CompressionType, IndexType, Writer

from common import messages as m
from common.config import RecorderConfig
from common.keys import Keys

log = logging.getLogger(__name__)

PROFILE = "surfpath"
LIBRARY = "surfpath-recorder"
COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
               "none": CompressionType.NONE}


# One message as the recorder takes it: key, msgpack payload, publish time (ns) or None,
# and the time it was received (ns) or None, so a message held back keeps its own time.
Pending = tuple[str, bytes, "int | None", "int | None"]


class RecorderError(OSError):
    """A recording file could not be opened or written. `unwritten` holds, in order, the
    messages that did not reach the disk (the failed chunk's), so the caller can keep them."""

    def __init__(self, message: str, unwritten: list[Pending] | None = None):
        super().__init__(message)
        self.unwritten = list(unwritten or [])


def schema_bytes(cls: type[m.Message]) -> bytes:
    return json.dumps(cls.json_schema(), sort_keys=True).encode()


def schema_name(cls: type[m.Message]) -> str:
    return f"surfpath.{cls.TYPE}"


class _FileOut:
    """The recording file as the MCAP writer sees it. Bytes wait here until `commit`
    writes them (the writer's own flushes write nothing), so after an error it is known
    exactly what reached the disk."""

    def __init__(self, path: Path):
        self.file = open(path, "xb", buffering=0)
        self.pending = bytearray()
        self.written = 0

    def write(self, data: bytes) -> int:
        self.pending += data
        return len(data)

    def tell(self) -> int:
        return self.written + len(self.pending)

    def flush(self) -> None:
        """The MCAP writer's flush: `commit` is ours to call."""

    def commit(self) -> None:
        """Write what is pending; raises OSError, keeping what did not reach the disk."""
        view = memoryview(self.pending)
        done = 0
        try:
            while done < len(view):
                done += self.file.write(view[done:])
        finally:
            view.release()
            del self.pending[:done]
            self.written += done

    def close(self) -> None:
        self.file.close()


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


class McapRecorder:
    """Writes bus messages to rotating MCAP files in `directory`; thread safe."""

    def __init__(self, directory: str | Path, keys: Keys, *, compression: str = "lz4",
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
        self._stream: _FileOut | None = None
        self._writer: Writer | None = None
        self._file: FileStats | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._unflushed: list[Pending] = []  # in the open chunk, not yet handed to the OS
        self._unflushed_bytes = 0
        self._on_disk = 0  # messages of the open file handed to the OS
        self._last_log_ns = 0
        self._disk_log_ns = 0  # log time of the last message that reached the disk
        self._last_flush = time.monotonic()

    @classmethod
    def from_config(cls, config: RecorderConfig, keys: Keys) -> McapRecorder:
        return cls(config.directory, keys, compression=config.compression,
                   chunk_size=config.chunk_size, flush_interval_s=config.flush_interval_s,
                   rotate_mb=config.rotate_mb, rotate_s=config.rotate_s)

    @property
    def current_path(self) -> Path | None:
        return self._file.path if self._file else None

    def write(self, key: str, payload: bytes, publish_time_ns: int | None = None,
              received_ns: int | None = None) -> bool:
        """Record one payload; False when the key carries no surfpath message type. Its
        log time is `received_ns` (default: now), never earlier than the last one's.

        Raises RecorderError, carrying the messages that did not reach the disk, when the
        file cannot be opened or written; the recorder then drops that file (deleting it if
        nothing of it reached the disk) and opens a new one on the next write.
        """
        cls = self.keys.message_type(key)
        if cls is None:
            self.stats.skipped_keys.add(key)
            return False
        message = (key, payload, publish_time_ns, received_ns)
        queued = False
        with self._lock:
            try:
                if self._writer is not None and self._age_due():
                    self._finish()
                if self._writer is None:
                    self._open()
                channel = self._channel(key, cls)
                self._unflushed.append(message)
                queued = True
                self._unflushed_bytes += len(payload)
                self.stats.messages += 1
                self.stats.payload_bytes += len(payload)
                # Kept in order under the lock, so the file is in log-time order.
                log_time = self._last_log_ns = max(received_ns or self._clock_ns(),
                                                   self._last_log_ns)
                seq = self._sequence[key] = self._sequence.get(key, 0) + 1
                self._writer.add_message(channel, log_time=log_time, data=payload,
                                         publish_time=publish_time_ns or log_time, sequence=seq)
                self._file.messages += 1
                self._file.payload_bytes += len(payload)
                self._flush_if_due()
                if self._stream.tell() + self._unflushed_bytes >= self.rotate_bytes:
                    self._finish()
            except OSError as exc:
                if not queued:  # it failed before reaching the chunk
                    self._unflushed.append(message)
                    self.stats.messages += 1
                    self.stats.payload_bytes += len(payload)
                raise self._failed("cannot write recording", exc) from exc
        return True

    def flush_if_due(self, force: bool = False) -> None:
        """Close the open chunk when it is older than the flush interval (a timer calls
        it), or now with `force`: then what was written has reached the OS."""
        with self._lock:
            try:
                self._flush_if_due(force)
            except OSError as exc:
                raise self._failed("cannot write recording", exc) from exc

    def close(self) -> None:
        """Finish the open file: last chunk, summary, index, footer."""
        with self._lock:
            try:
                self._finish()
            except OSError as exc:
                raise self._failed("cannot finish recording", exc) from exc

    # -- internals, called with the lock held

    def _open(self) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        path = self.directory / f"surfpath-{stamp}.mcap"
        n = 1
        while path.exists():
            path = self.directory / f"surfpath-{stamp}-{n}.mcap"
            n += 1
        stream = _FileOut(path)
        # Chunks are closed here (by size or age), so the open chunk's size is known.
        # No message-index records after each chunk: a commit then ends with its chunk, so
        # a failed commit means an incomplete chunk. Chunk indexes in the summary still
        # let readers seek by time.
        writer = Writer(stream, chunk_size=1 << 62, compression=COMPRESSION[self.compression],
                        index_types=IndexType.ALL & ~IndexType.MESSAGE)
        writer.start(profile=PROFILE, library=LIBRARY)
        self._stream, self._writer, self._file = stream, writer, FileStats(path)
        self._schemas.clear()
        self._channels.clear()
        self._sequence.clear()
        self._on_disk = 0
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

    def _flush_if_due(self, force: bool = False) -> None:
        if self._writer is None or not self._unflushed:
            return
        if (force or self._unflushed_bytes >= self.chunk_size
                or time.monotonic() - self._last_flush >= self.flush_interval_s):
            self._writer.flush()  # the chunk, into the pending bytes
            self._stream.commit()  # to the OS: a full disk shows here
            self._chunk_on_disk()
            self._last_flush = time.monotonic()

    def _chunk_on_disk(self) -> None:
        self._disk_log_ns = self._last_log_ns
        self._on_disk += len(self._unflushed)
        self._unflushed.clear()
        self._unflushed_bytes = 0

    def _age_due(self) -> bool:
        return self.rotate_s > 0 and time.monotonic() - self._file.opened_monotonic >= self.rotate_s

    def _finish(self) -> None:
        if self._writer is None:
            return
        # The last chunk first, on its own: if the summary then fails, that chunk is known
        # to be on disk and is not handed back as unwritten (which would record it twice).
        self._flush_if_due(force=True)
        self._writer.finish()
        self._stream.commit()
        self._stream.close()
        log.info("closed %s: %d messages, %.1f MB of payload", self._file.path,
                 self._file.messages, self._file.payload_bytes / 1e6)
        self._writer = self._stream = self._file = None
        self._unflushed.clear()
        self._unflushed_bytes = 0

    def _failed(self, what: str, exc: OSError) -> RecorderError:
        """Drop the failed file and hand back what did not reach the disk. What did stays
        readable as a truncated file; a file that got nothing is deleted, so a disk that
        stays full does not fill the folder with empty files."""
        error = RecorderError(f"{what} in {self.directory}: {exc}", self._unflushed)
        self._last_log_ns = self._disk_log_ns  # handed back, they keep their own times
        self.stats.messages -= len(self._unflushed)
        self.stats.payload_bytes -= sum(len(pending[1]) for pending in self._unflushed)
        path = self._file.path if self._file and not self._on_disk else None
        if self._stream is not None:
            try:
                self._stream.close()
            except OSError:
                log.debug("closing a failed recording also failed", exc_info=True)
        if path is not None:
            path.unlink(missing_ok=True)
            self.stats.files.remove(path)
        self._writer = self._stream = self._file = None
        self._unflushed = []
        self._unflushed_bytes = 0
        return error
