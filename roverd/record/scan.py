"""One MCAP file's messages in log-time order, read by the mcap library: the reference reader.

`FileScan` reads every record with mcap's StreamReader; `roverd.record.fast_scan.FastFileScan` parses the same
records faster and hands over to this path wherever it is not sure to read exactly as the library does. The
state both share (channels, schemas, pending messages, the chunk-index ordering) lives here.

Every file is read in one linear pass, chunk by chunk. For a complete file the summary's chunk index says when
no later chunk can hold an earlier message, so messages stream out in order with bounded memory. A file without
a usable summary (the writer was killed) is read as far as its records are whole; damage at the tail (a
half-written chunk) ends the read there, keeping every complete chunk before it, and the messages are sorted at
the end.
"""

from __future__ import annotations

import bisect
import math
from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from operator import itemgetter
from pathlib import Path
from typing import Any

from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from roverd.record.schema import METADATA_NAME

# An MCAP file's first (and last) 8 bytes: mcap.writer.MCAP0_MAGIC, written out here because importing the
# writer (its package version lookup) costs a reader ~35 ms.
MCAP_MAGIC = b"\x89MCAP0\r\n"

Info = tuple[str, str, str]  # what a channel's messages carry: topic, schema name, message encoding
Item = tuple[int, Info, bytes]  # one undecoded message: log time (ns), its channel's Info, data
log_time = itemgetter(0)
MISS: Any = object()
NO_CHANNEL: Info = ("<no channel>", "", "")  # marks messages of an unknown channel in a chunk being parsed


@dataclass
class ReadReport:
    """What reading a log found: files, counts, and which files had to be recovered."""

    files: list[Path] = field(default_factory=list)
    messages: int = 0  # decoded and yielded
    skipped: Counter[str] = field(default_factory=Counter)  # topic -> messages not decoded (unknown or bad)
    recovered: list[Path] = field(default_factory=list)  # read without a summary (writer did not finish)
    truncated: dict[Path, str] = field(default_factory=dict)  # file -> the damage that ended its read
    metadata: list[dict[str, str]] = field(default_factory=list)  # the "roverd" record of each file
    start_ns: int | None = None  # first and last log time yielded
    end_ns: int | None = None

    @property
    def duration_s(self) -> float:
        """Seconds between the first and last message yielded."""
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9


def chunk_start_times(fp: Any) -> list[int] | None:
    """Each chunk's first log time in file order, from the summary; None when the file has no usable summary."""
    try:
        summary = SeekingReader(fp).get_summary()
    except Exception:  # any damage at the end means there is no usable footer/summary
        return None
    if summary is None:
        return None
    return [ci.message_start_time for ci in sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset)]


class FileScan:
    """The messages of one file in log-time order, read by the mcap library.

    Pending messages are (log_time_ns, (topic, schema_name, encoding), data) tuples; with `wanted`, messages of
    other topics are dropped as soon as their channel id is read.
    """

    def __init__(
        self, fp: Any, path: Path, report: ReadReport, starts: list[int] | None, wanted: frozenset[str] | None
    ) -> None:
        self.fp, self.path, self.report, self.wanted = fp, path, report, wanted
        self.later_min: list[float] = []
        if starts is not None:
            self.later_min = [math.inf] * (len(starts) + 1)
            for i in range(len(starts) - 1, -1, -1):
                self.later_min[i] = min(starts[i], self.later_min[i + 1])
        self.indexed = starts is not None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.infos: dict[int, Info | None] = {}  # channel id -> what its messages carry (None: not wanted)
        self.pending: list[Item] = []
        self.meta_seen = False
        self.chunk_no = 0

    # --- shared by both parsers ---

    def info(
        self,
        channel_id: int,
        channels: Mapping[int, Channel],
        schemas: Mapping[int, Schema],
        cache: dict[int, Info | None],
    ) -> Info | None:
        """What a message of this channel carries, NO_CHANNEL for an unknown channel, None if not wanted."""
        channel = channels.get(channel_id)
        if channel is None:
            return NO_CHANNEL  # not cached: the channel may still be defined later
        if self.wanted is not None and channel.topic not in self.wanted:
            cache[channel_id] = None
            return None
        schema = schemas.get(channel.schema_id)
        info = (channel.topic, schema.name if schema is not None else "", channel.message_encoding)
        cache[channel_id] = info
        return info

    def metadata(self, record: Metadata) -> None:
        if record.name == METADATA_NAME and not self.meta_seen:
            self.report.metadata.append(dict(record.metadata))
            self.meta_seen = True

    def chunk_done(self) -> list[Item]:
        """After a chunk: the pending messages no later chunk can precede (none without an index)."""
        if not self.indexed:
            return []
        self.chunk_no += 1
        threshold = self.later_min[self.chunk_no] if self.chunk_no < len(self.later_min) else math.inf
        pending = self.pending
        pending.sort(key=log_time)  # stable, and nearly sorted already: cheap
        cut = bisect.bisect_right(pending, threshold, key=log_time)
        out = pending[:cut]
        del pending[:cut]
        return out

    def run(self) -> Iterator[list[Item]]:
        """Every message of the file in batches; what came before damage is kept."""
        yield from self.library(0)
        self.pending.sort(key=log_time)
        yield self.pending

    # --- the mcap library's path ---

    def library(self, offset: int) -> Iterator[list[Item]]:
        """Records from `offset` (a record boundary, or 0 for the magic) read by the mcap library."""
        self.fp.seek(offset)
        records = StreamReader(self.fp, skip_magic=offset > 0, emit_chunks=True).records

        def take(record: Any) -> None:
            if isinstance(record, Schema):
                self.schemas[record.id] = record
                self.infos.clear()
            elif isinstance(record, Channel):
                self.channels[record.id] = record
                self.infos.clear()
            elif isinstance(record, Message):
                info = self.infos.get(record.channel_id, MISS)
                if info is MISS:
                    info = self.info(record.channel_id, self.channels, self.schemas, self.infos)
                if info is NO_CHANNEL:
                    self.report.skipped["<no channel>"] += 1
                elif info is not None:
                    self.pending.append((record.log_time, info, bytes(record.data)))

        while True:
            try:
                record = next(records)
                if isinstance(record, Chunk):
                    for inner in breakup_chunk(record):
                        take(inner)
                else:
                    take(record)
            except StopIteration:
                break
            except Exception as exc:  # a killed writer leaves any kind of partial record
                self.report.truncated[self.path] = f"{type(exc).__name__}: {exc}"
                break
            if isinstance(record, Metadata):
                self.metadata(record)
            if isinstance(record, Chunk):
                yield self.chunk_done()
