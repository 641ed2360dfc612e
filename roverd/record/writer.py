"""MCAP recording of bus topics: JSON messages with JSON schemas, chunked and flushed so a crash loses ~1 s.

`McapLogWriter` is the synchronous file side (one channel per topic, log_time = the message's `t` in ns of the
laptop's monotonic clock, rotation by size or time). `Recorder` is the daemon side: it subscribes to a list of
topics with policy "all", drains them a few times a second and writes what it got; `start(path)` and `stop()`
toggle recording while it runs.

Crash safety: the mcap library keeps messages in memory until a chunk closes. A chunk is closed and written to
the OS when it reaches `chunk_size_bytes` or `flush_interval_s` after the last flush, whichever comes first, so
a `kill -9` loses at most flush_interval_s + the recorder's poll period of messages (the file then has no
summary; `roverd.record.reader` recovers every complete chunk). The OS page cache survives a killed process;
`fsync=True` also survives a power cut, at the cost of a disk sync per flush.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any, Literal

from mcap.writer import CompressionType, Writer

import roverd
from roverd.bus import Bus, Subscription
from roverd.clock import MONOTONIC, Clock
from roverd.record.schema import METADATA_NAME, codec
from roverd.topics import TopicName

log = logging.getLogger(__name__)

_MAX_LOG_TIME_NS = 2**64 - 1
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


@dataclass(frozen=True)
class WriterSettings:
    """How recordings are written: chunking, flushing and rotation."""

    chunk_size_bytes: int = 64 * 1024  # small chunks: less to lose, Foxglove still seeks fast
    flush_interval_s: float = 0.5  # close the open chunk at least this often (crash loss bound)
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    rotate_mb: float | None = None  # start a new numbered file past this size (MB = 1e6 bytes)
    rotate_s: float | None = None  # ... or when the messages' t has advanced this far in the file
    fsync: bool = False  # fsync after each flush (survives power loss, not just a killed process)

    @property
    def rotates(self) -> bool:
        """True when recordings are split into numbered files."""
        return self.rotate_mb is not None or self.rotate_s is not None


def numbered_path(path: Path, index: int) -> Path:
    """The index-th file of a rotated recording: drive.mcap -> drive_0000.mcap, drive_0001.mcap, ..."""
    return path.with_name(f"{path.stem}_{index:04d}{path.suffix or '.mcap'}")


def _create(path: Path) -> IO[bytes]:
    """A new file at path, open for writing: never an existing recording (O_EXCL), never through a symlink."""
    # O_CREAT | O_EXCL fails on any existing name, a symlink (even a dangling one) included, so a reused name
    # cannot truncate a recording and a link planted in the directory cannot send the bytes elsewhere;
    # O_NOFOLLOW says the same where O_EXCL alone is weaker (some network file systems).
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
    fd = os.open(path, flags, 0o644)
    try:
        return os.fdopen(fd, "wb")
    except BaseException:
        os.close(fd)
        raise


def _unique(path: Path, attempt: int) -> Path:
    """The attempt-th alternative name for path: drive.mcap, drive-1.mcap, drive-2.mcap, ..."""
    return path if attempt == 0 else path.with_name(f"{path.stem}-{attempt}{path.suffix}")


def _size_on_disk(fp: IO[bytes]) -> int:
    """Bytes of the open file that reached it (after a failed write, fewer than the writer's position)."""
    try:
        return os.fstat(fp.fileno()).st_size
    except OSError:
        return fp.tell()


def log_time_ns(t: float) -> int:
    """MCAP log time (ns, uint64) for a message time t (s); negative and non-finite times give 0."""
    if not math.isfinite(t) or t <= 0.0:
        return 0
    return min(round(t * 1e9), _MAX_LOG_TIME_NS)


@dataclass
class _Channel:
    channel_id: int
    sequence: int = 0


class McapLogWriter:
    """Writes bus messages to an MCAP file (or a rotated series of them); call `close()` at the end.

    Files are always new: an existing name is FileExistsError, unless `unique`, which takes the first free
    name of drive.mcap, drive-1.mcap, drive-2.mcap, ... instead.
    """

    def __init__(
        self,
        path: str | Path,
        settings: WriterSettings | None = None,
        *,
        topics: Sequence[TopicName[Any]] = (),
        config_toml: str = "",
        clock: Clock = MONOTONIC,
        wall_clock: Callable[[], float] = time.time,
        unique: bool = False,
    ) -> None:
        self.base_path = Path(path)
        self._unique = unique
        self.settings = settings or WriterSettings()
        if self.settings.chunk_size_bytes < 1 or not self.settings.flush_interval_s > 0.0:
            raise ValueError("chunk_size_bytes and flush_interval_s must be positive")
        self._topics = list(topics)
        self._config_toml = config_toml
        self._clock = clock
        self._wall_clock = wall_clock
        self.paths: list[Path] = []
        self.messages = 0  # written over all files
        self.bytes_closed = 0  # size of the files already rotated out
        self._fp: IO[bytes] | None = None
        self._mcap: Writer | None = None
        self._channels: dict[str, _Channel] = {}
        self._schemas: dict[type, int] = {}
        self._last_flush_s = 0.0
        self._file_t0: float | None = None
        self._last_log_time = 0
        self._closed = False
        self._open_next()

    # --- files ---

    def _path(self, index: int) -> Path:
        return numbered_path(self.base_path, index) if self.settings.rotates else self.base_path

    def _create_next(self) -> tuple[Path, IO[bytes]]:
        index = len(self.paths)
        self._path(index).parent.mkdir(parents=True, exist_ok=True)
        if index > 0 or not self._unique:
            return self._path(index), _create(self._path(index))
        base = self.base_path
        for attempt in range(1000):
            self.base_path = _unique(base, attempt)
            try:
                return self._path(index), _create(self._path(index))
            except FileExistsError:
                continue
        self.base_path = base
        raise FileExistsError(f"{base} and 999 alternative names exist")

    def _open_next(self) -> None:
        path, fp = self._create_next()  # fp is owned by this object until _close_file
        index = len(self.paths)
        try:
            writer = Writer(
                fp,
                chunk_size=self.settings.chunk_size_bytes,
                compression=_COMPRESSION[self.settings.compression],
            )
            writer.start(profile="", library=f"roverd {roverd.__version__}")
            # The wall-clock anchor: both clocks read back to back, so wall = wall_time + (t - monotonic).
            mono, wall = self._clock.now(), self._wall_clock()
            writer.add_metadata(
                METADATA_NAME,
                {
                    "roverd_version": roverd.__version__,
                    "wall_time_unix_s": repr(wall),
                    "wall_time_utc": datetime.fromtimestamp(wall, UTC).isoformat(),
                    "monotonic_s": repr(mono),
                    "log_time": "message t: laptop monotonic clock, ns",
                    "host": socket.gethostname(),
                    "file_index": str(index),
                    "config_toml": self._config_toml,
                },
            )
            self._fp, self._mcap = fp, writer
            self._channels.clear()
            self._schemas.clear()
            self._file_t0 = None
            for spec in self._topics:
                self._channel(spec.name, spec.msg_type)
            self._flush_now()
        except BaseException:
            self._fp = self._mcap = None
            fp.close()
            raise
        self.paths.append(path)

    def _close_file(self) -> None:
        if self._mcap is None or self._fp is None:
            return
        mcap, fp = self._mcap, self._fp
        self._mcap = self._fp = None
        try:
            mcap.finish()  # type: ignore[no-untyped-call]
            fp.flush()
            if self.settings.fsync:
                os.fsync(fp.fileno())
        finally:
            # What the file holds, also when finishing failed (a full disk): the status must not say 0.
            self.bytes_closed += _size_on_disk(fp)
            fp.close()

    def _channel(self, topic: str, msg_type: type) -> _Channel:
        assert self._mcap is not None
        schema_id = self._schemas.get(msg_type)
        if schema_id is None:
            c = codec(msg_type)
            schema_id = self._mcap.register_schema(name=c.name, encoding="jsonschema", data=c.schema_bytes)
            self._schemas[msg_type] = schema_id
        ch = _Channel(self._mcap.register_channel(topic=topic, message_encoding="json", schema_id=schema_id))
        self._channels[topic] = ch
        return ch

    # --- writing ---

    def write(self, topic: str, msg: Any, now: float | None = None) -> None:
        """Append one message published on topic (log time = msg.t); rotates and flushes when due. `now`: the
        clock's reading when it was published, for a caller that writes a batch later (default: the clock's)."""
        if self._closed:
            raise RuntimeError("writer is closed")
        data = codec(type(msg)).encode(msg)
        t = float(msg.t)
        if self._mcap is None:
            self._open_next()
        if self._due_for_rotation(t):
            self._close_file()
            self._open_next()
        assert self._mcap is not None
        if math.isfinite(t) and self._file_t0 is None:
            self._file_t0 = t
        ch = self._channels.get(topic) or self._channel(topic, type(msg))
        ns = log_time_ns(t) if math.isfinite(t) else self._last_log_time
        self._last_log_time = ns
        self._mcap.add_message(channel_id=ch.channel_id, log_time=ns, publish_time=ns, data=data, sequence=ch.sequence)
        ch.sequence = (ch.sequence + 1) & 0xFFFFFFFF
        self.messages += 1
        self.maybe_flush(now)

    def _due_for_rotation(self, t: float) -> bool:
        s = self.settings
        if s.rotate_s is not None and self._file_t0 is not None and math.isfinite(t):
            if t - self._file_t0 >= s.rotate_s:
                return True
        if s.rotate_mb is not None and self._fp is not None:
            return self._fp.tell() >= s.rotate_mb * 1e6
        return False

    def maybe_flush(self, now: float | None = None) -> bool:
        """Close the open chunk and hand it to the OS if flush_interval_s has passed by `now` (default: the
        clock's reading); True if it flushed."""
        if now is None:
            now = self._clock.now()
        if self._mcap is None or now - self._last_flush_s < self.settings.flush_interval_s:
            return False
        self._flush_now(now)
        return True

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the OS."""
        if self._mcap is not None:
            self._flush_now()

    def _flush_now(self, now: float | None = None) -> None:
        assert self._mcap is not None and self._fp is not None
        self._mcap.flush()  # type: ignore[no-untyped-call]  # finishes the chunk in progress and flushes the stream
        if self.settings.fsync:
            os.fsync(self._fp.fileno())
        self._last_flush_s = self._clock.now() if now is None else now

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the OS over all files of this recording."""
        return self.bytes_closed + (self._fp.tell() if self._fp is not None else 0)

    def close(self) -> None:
        """Write the summary and index and close the file; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._close_file()

    def __enter__(self) -> McapLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- the daemon side -----------------------------------------------------------------------------------------


@dataclass
class RecorderStatus:
    """What the API shows about the recorder."""

    recording: bool
    path: str | None
    files: list[str]
    messages: int
    bytes: int
    dropped: int  # messages refused by full subscription queues (the recorder fell behind)
    encode_errors: int
    error: str | None


def _batch_key(item: tuple[str, Any]) -> float:
    t = float(item[1].t)
    return t if t == t else -math.inf


class Recorder:
    """Records a set of bus topics to MCAP while running; `start(path)` / `stop()` toggle it."""

    def __init__(
        self,
        bus: Bus,
        topics: Sequence[TopicName[Any]],
        settings: WriterSettings | None = None,
        *,
        config_toml: str = "",
        poll_s: float = 0.1,
        queue_len: int = 20_000,
        max_batch: int = 1000,
        max_slice_s: float = 0.01,
        name: str = "recorder",
        clock: Clock = MONOTONIC,
    ) -> None:
        self._bus = bus
        self._clock = clock
        self._topics = list(topics)
        self.settings = settings or WriterSettings()
        self._config_toml = config_toml
        self._poll_s = poll_s
        self._queue_len = queue_len
        self._name = name
        self._subs: list[tuple[str, Subscription[Any]]] = []
        self._writer: McapLogWriter | None = None
        self._files: list[Path] = []
        self._messages = 0
        self._bytes = 0
        self._dropped = 0
        self._encode_errors = 0
        self.error: str | None = None
        self._backlog: list[tuple[str, Any]] = []  # drained but not yet written (run() writes in slices)
        self._max_batch = max_batch
        self._max_slice_s = max_slice_s
        self._closed = False
        self._wake = asyncio.Event()

    @property
    def recording(self) -> bool:
        """True between start() and stop()."""
        return self._writer is not None

    def start(self, path: str | Path, *, unique: bool = False) -> Path:
        """Begin recording to path, a new file (stopping a recording in progress first); returns the first file.

        An existing path is FileExistsError (never truncated); with `unique`, a free variant of the name is taken.
        """
        if self._closed:
            raise RuntimeError("recorder is closed")
        self.stop()
        self.error = None
        # Subscribe before opening so nothing published from now on is missed; the queues hold it meanwhile.
        self._subs = [
            (spec.name, self._bus.get(spec).subscribe(self._name, policy="all", maxlen=self._queue_len))
            for spec in self._topics
        ]
        try:
            self._writer = McapLogWriter(path, self.settings, topics=self._topics, config_toml=self._config_toml,
                                         clock=self._clock, unique=unique)
        except OSError as exc:
            self._unsubscribe()
            self.error = f"cannot open {path}: {exc.strerror or exc}"
            # A name in use is a refused request, not a fault of the recorder.
            level = logging.WARNING if isinstance(exc, FileExistsError) else logging.ERROR
            log.log(level, "event=record_open_failed path=%s error=%s", path, exc)
            raise
        self._files, self._messages, self._bytes, self._dropped, self._encode_errors = [], 0, 0, 0, 0
        log.info("event=record_start path=%s topics=%d", self._writer.paths[0], len(self._subs))
        return self._writer.paths[0]

    def stop(self) -> list[Path]:
        """Write what is queued, close the file(s) and unsubscribe; returns the files written. No-op if idle."""
        writer = self._writer
        if writer is None:
            return []
        try:
            self.pump()
        finally:
            self._unsubscribe()
            self._writer = None
            self._finish(writer)
        log.info("event=record_stop files=%d messages=%d bytes=%d", len(self._files), self._messages, self._bytes)
        return self._files

    def _finish(self, writer: McapLogWriter) -> None:
        """Close writer, keeping its files and the bytes they hold for status(), even if closing fails."""
        try:
            writer.close()
        except OSError as exc:
            if self.error is None:
                self.error = f"closing {writer.paths[-1]}: {exc}"
            log.error("event=record_close_failed path=%s error=%s", writer.paths[-1], exc)
        finally:
            self._files, self._bytes = list(writer.paths), writer.bytes_written

    def _unsubscribe(self) -> None:
        self._backlog = []
        for _, sub in self._subs:
            self._dropped += sub.stats.dropped
            sub.close()
        self._subs = []

    def pump(self, max_messages: int | None = None, max_s: float | None = None) -> int:
        """Write queued messages (oldest t first, at most max_messages, for at most about max_s of time) and flush
        if due; returns how many. What is left stays in the backlog, in order, for the next call."""
        writer = self._writer
        if writer is None:
            return 0
        fresh: list[tuple[str, Any]] = []
        for topic, sub in self._subs:
            fresh.extend((topic, msg) for msg in sub.drain())
        # Oldest t first across topics; the sort is stable, so each topic keeps its own order (NaN t first).
        fresh.sort(key=_batch_key)
        self._backlog.extend(fresh)
        if max_messages is None or len(self._backlog) <= max_messages:
            batch, self._backlog = self._backlog, []
        else:
            batch, self._backlog = self._backlog[:max_messages], self._backlog[max_messages:]
        written = 0
        # A slice ends after max_s as well as after max_messages: a slower machine (or a burst of large
        # messages) must not make one slice hold the event loop longer. The clock is read every 32 messages.
        started = time.perf_counter() if max_s is not None else 0.0
        try:
            for i, (topic, msg) in enumerate(batch):
                if max_s is not None and i & 31 == 31 and time.perf_counter() - started > max_s:
                    self._backlog[:0] = batch[i:]
                    break
                try:
                    writer.write(topic, msg)
                except (TypeError, ValueError) as exc:
                    self._encode_errors += 1
                    if self._encode_errors == 1 or self._encode_errors % 1000 == 0:
                        log.error(
                            "event=record_encode_failed topic=%s count=%d error=%s", topic, self._encode_errors, exc
                        )
                    continue
                written += 1
            writer.maybe_flush()
        except OSError as exc:
            # A full or vanished disk must not take the rover down: stop recording and say why.
            self.error = f"writing {writer.paths[-1]}: {exc}"
            log.error("event=record_write_failed path=%s error=%s", writer.paths[-1], exc)
            self._unsubscribe()
            self._writer = None
            self._finish(writer)
        self._messages += written
        return written

    def status(self) -> RecorderStatus:
        """Counters and state for the API and /metrics."""
        writer = self._writer
        dropped = self._dropped + sum(sub.stats.dropped for _, sub in self._subs)
        return RecorderStatus(
            recording=writer is not None,
            path=str(writer.paths[-1]) if writer is not None else None,
            files=[str(p) for p in (writer.paths if writer is not None else self._files)],
            messages=self._messages,
            bytes=writer.bytes_written if writer is not None else self._bytes,
            dropped=dropped,
            encode_errors=self._encode_errors,
            error=self.error,
        )

    async def run(self) -> None:
        """Write queued messages every poll_s until close(); idles while not recording."""
        while not self._closed:
            # Bounded slices, so a backlog (after a stall) never holds the event loop for long.
            self.pump(self._max_batch, self._max_slice_s)
            if self._backlog:
                await asyncio.sleep(0)
                continue
            try:
                async with asyncio.timeout(self._poll_s):
                    await self._wake.wait()
            except TimeoutError:
                pass
        self.stop()

    def close(self) -> None:
        """Stop recording and end run(); safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self.stop()
        self._wake.set()
