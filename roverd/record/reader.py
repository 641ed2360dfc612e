"""Reading roverd MCAP recordings back into (topic, message) pairs in log-time order.

Every file is read in one linear pass, chunk by chunk. For a complete file
the summary's chunk index says when no later chunk can hold an earlier message, so messages stream out in order
with bounded memory. A file without a usable summary (the writer was killed) is read as far as its records are
whole; damage at the tail (a half-written chunk) ends the read there, keeping every complete chunk before it,
and the messages are sorted at the end. A rotated recording (drive_0000.mcap, drive_0001.mcap, ...) is merged
into one stream.

Speed: records are parsed straight from a memory map of the file (struct over the decompressed chunk, the same
decompression calls as the mcap library), messages of unwanted topics are dropped by channel id before anything
is built, and JSON is decoded by the codecs' fast path. Whatever that parser is not sure to read exactly as the
mcap library does (a torn or malformed record, an unknown compression, the footer) is handed over to the
library's StreamReader from that record on, so the results are the library's, only sooner.
"""

from __future__ import annotations

import bisect
import heapq
import io
import logging
import math
import mmap
import struct
from collections import Counter
from collections.abc import Callable, Generator, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import chain
from operator import itemgetter
from pathlib import Path
from typing import Any

from mcap import stream_reader as _mcap_stream
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    DataEnd,
    Header,
    McapRecord,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import MCAP0_MAGIC

from roverd.record.schema import TOPIC_TYPES, codec
from roverd.record.writer import METADATA_NAME

log = logging.getLogger(__name__)

Info = tuple[str, str, str]  # what a channel's messages carry: topic, schema name, message encoding
Item = tuple[int, Info, bytes]  # one undecoded message: log time (ns), its channel's Info, data
Buffer = bytes | mmap.mmap
_log_time = itemgetter(0)
# The decompressors the mcap library itself imported (None when it could not).
_zstandard: Any = getattr(_mcap_stream, "zstandard", None)
_lz4: Any = getattr(_mcap_stream, "lz4", None)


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


@dataclass(frozen=True)
class RawMessage:
    """One undecoded message of a file."""

    log_time_ns: int
    topic: str
    schema_name: str
    encoding: str
    data: bytes


def log_files(path: str | Path) -> list[Path]:
    """The files of a recording: the file itself, its rotated series (stem_0000.mcap ...), or a folder's .mcap."""
    p = Path(path)
    if p.is_dir():
        found = sorted(p.glob("*.mcap"))
        if not found:
            raise FileNotFoundError(f"no .mcap files in {p}")
        return found
    if p.exists():
        return [p]
    series = sorted(p.parent.glob(f"{p.stem}_[0-9][0-9][0-9][0-9]{p.suffix or '.mcap'}"))
    if not series:
        raise FileNotFoundError(f"no recording at {p} (nor {p.stem}_0000{p.suffix or '.mcap'} ...)")
    return series


# --- one file's messages -----------------------------------------------------------------------------------

_RECORD_LIMIT = 4 * 2**30  # the mcap StreamReader's default record_size_limit
_HEAD = struct.Struct("<BQ")  # opcode, record length
_MSG = struct.Struct("<BQHIQ")  # opcode, length, channel id, sequence, log time: a Message record's head
_MSG_HEAD = struct.Struct("<BQH")  # opcode, length, channel id
_CHUNK = struct.Struct("<QQQII")  # message start/end time, uncompressed size and crc, compression length
_U32, _U64 = struct.Struct("<I"), struct.Struct("<Q")
_FOOTER_RECORD = 9 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
_MISS: Any = object()
_NO_CHANNEL: Info = ("<no channel>", "", "")  # marks messages of an unknown channel in a chunk being parsed
_PARSERS: dict[int, Callable[[ReadDataStream], McapRecord]] = {
    Opcode.ATTACHMENT: Attachment.read,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.DATA_END: DataEnd.read,
    Opcode.HEADER: Header.read,
    Opcode.METADATA: Metadata.read,
    Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.STATISTICS: Statistics.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read,
}
_FAST = True  # False reads every file with the mcap library alone (the reference the tests compare against)


class _Unsure(Exception):
    """The fast parser met something it does not handle exactly like the mcap library: hand over to it."""


def _parse_rare(opcode: int, buf: Buffer, start: int, length: int, exact: bool) -> McapRecord:
    """A Schema/Channel/Metadata/... record parsed by the mcap library from buf[start:start+length].

    One byte past the record is offered so that a parse that would run past its record (which the library then
    does on the real stream) shows up as consuming more than `length`; `exact` (records inside a chunk, which
    the library does not pad to their length) also rejects a parse that consumes less.
    """
    stream = ReadDataStream(io.BytesIO(buf[start : start + length + 1]))
    record = _PARSERS[opcode](stream)
    if stream.count > length or (exact and stream.count != length):
        raise _Unsure("record fields do not fit its length")
    return record


def _skip_index(opcode: int, buf: Buffer, start: int, length: int) -> tuple[int, int]:
    """Check that the library parses a MessageIndex or ChunkIndex record within its length.

    Returns a ChunkIndex's (message_start_time, chunk_start_offset); (0, 0) for a MessageIndex.
    """
    p = start
    end = start + length
    if opcode == Opcode.MESSAGE_INDEX:
        if length < 6:
            raise _Unsure("short message index")
        n = _U32.unpack_from(buf, p + 2)[0]
        p += 6 + -(-n // 16) * 16  # the library reads whole (time, offset) pairs until it has n bytes
    else:
        if length < 36:
            raise _Unsure("short chunk index")
        n = _U32.unpack_from(buf, p + 32)[0]
        p += 36 + -(-n // 10) * 10 + 8
        if p + 4 > end:
            raise _Unsure("short chunk index")
        n = _U32.unpack_from(buf, p)[0]
        if p + 4 + n > end:
            raise _Unsure("short chunk index")
        str(buf[p + 4 : p + 4 + n], "utf-8")
        p += 4 + n + 16
    if p > end:
        raise _Unsure("index fields do not fit its length")
    if opcode == Opcode.CHUNK_INDEX:
        return _U64.unpack_from(buf, start)[0], _U64.unpack_from(buf, start + 16)[0]
    return 0, 0


def _decompress(compression: bytes, data: bytes, uncompressed_size: int, zstd: Any) -> bytes:
    """A chunk's records, decompressed as the mcap library does.

    zstandard.decompress(data, n), which the library calls, is ZstdDecompressor().decompress(data,
    max_output_size=n); `zstd` is one such decompressor, reused (its one-shot decompress keeps no state).
    """
    if compression == b"zstd" and zstd is not None:
        out: bytes = zstd.decompress(data, max_output_size=uncompressed_size)
        return out
    if compression == b"lz4" and _lz4 is not None:
        out = _lz4.decompress(data)
        return out
    if compression == b"":
        return data
    raise _Unsure("compression the fast parser does not handle")


def _chunk_start_times(fp: Any) -> list[int] | None:
    """Each chunk's first log time in file order, from the summary; None when the file has no usable summary."""
    if _FAST:
        try:
            return _fast_chunk_start_times(fp)
        except Exception:  # _Unsure or anything unforeseen: the library decides
            pass
    try:
        summary = SeekingReader(fp).get_summary()
    except Exception:  # any damage at the end means there is no usable footer/summary
        return None
    if summary is None:
        return None
    return [ci.message_start_time for ci in sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset)]


def log_span_s(path: str | Path) -> float | None:
    """Seconds from a log's first to last message (over its rotated files) from the summaries; None without one."""
    start: int | None = None
    end: int | None = None
    for file in log_files(path):
        try:
            with open(file, "rb") as fp:
                stats = SeekingReader(fp).get_summary()
        except Exception:  # damage at the end: no usable summary (the reader recovers such files itself)
            return None
        if stats is None or stats.statistics is None or not stats.statistics.message_count:
            return None
        s, e = stats.statistics.message_start_time, stats.statistics.message_end_time
        start = s if start is None else min(start, s)
        end = e if end is None else max(end, e)
    return None if start is None or end is None else (end - start) / 1e9


def _fast_chunk_start_times(fp: Any) -> list[int] | None:
    """What _chunk_start_times gets from the mcap SeekingReader, read with struct; raises _Unsure when unsure."""
    with mmap.mmap(fp.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        size = len(mm)
        if mm[:8] != MCAP0_MAGIC:
            raise _Unsure("no magic")  # SeekingReader reads it first
        off = size - _FOOTER_RECORD - len(MCAP0_MAGIC)  # where SeekingReader looks for the footer
        if off < 0:
            raise _Unsure("no room for a footer")
        opcode, length = _HEAD.unpack_from(mm, off)
        if opcode != Opcode.FOOTER or length > _RECORD_LIMIT:
            raise _Unsure("no footer")
        off = _U64.unpack_from(mm, off + 9)[0]  # summary_start
        if off == 0:
            return None
        indexes: list[tuple[int, int]] = []
        while True:  # the summary's records up to the footer, each checked as the library would parse it
            if off + 9 > size:
                raise _Unsure("summary runs past the end of the file")
            opcode, length = _HEAD.unpack_from(mm, off)
            start, end = off + 9, off + 9 + length
            if length > _RECORD_LIMIT or end > size:
                raise _Unsure("summary record runs past the end of the file")
            if opcode == Opcode.FOOTER:
                if length < 20 or _U64.unpack_from(mm, start)[0] == 0:
                    raise _Unsure("odd footer")
                break
            if opcode == Opcode.CHUNK_INDEX:
                indexes.append(_skip_index(opcode, mm, start, length))
            elif opcode == Opcode.MESSAGE_INDEX:
                _skip_index(opcode, mm, start, length)
            elif opcode in _PARSERS:
                _parse_rare(opcode, mm, start, length, exact=False)
            elif opcode in (Opcode.CHUNK, Opcode.MESSAGE):
                raise _Unsure("chunk or message in the summary")
            off = end
    # sorted() by chunk_start_offset is stable, as the library path's sort is
    return [t for t, _ in sorted(indexes, key=itemgetter(1))]


class _FileScan:
    """The messages of one file in log-time order: the fast parser, handing over to the mcap library if unsure.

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
        self.zstd: Any = None

    # --- shared by both parsers ---

    def info(
        self,
        channel_id: int,
        channels: Mapping[int, Channel],
        schemas: Mapping[int, Schema],
        cache: dict[int, Info | None],
    ) -> Info | None:
        """What a message of this channel carries, _NO_CHANNEL for an unknown channel, None if not wanted."""
        channel = channels.get(channel_id)
        if channel is None:
            return _NO_CHANNEL  # not cached: the channel may still be defined later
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
        pending.sort(key=_log_time)  # stable, and nearly sorted already: cheap
        cut = bisect.bisect_right(pending, threshold, key=_log_time)
        out = pending[:cut]
        del pending[:cut]
        return out

    def run(self) -> Iterator[list[Item]]:
        """Every message of the file in batches, fast where possible; what came before damage is kept."""
        resume = (yield from self.fast()) if _FAST else 0
        yield from self.library(resume)
        self.pending.sort(key=_log_time)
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
                info = self.infos.get(record.channel_id, _MISS)
                if info is _MISS:
                    info = self.info(record.channel_id, self.channels, self.schemas, self.infos)
                if info is _NO_CHANNEL:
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

    # --- the fast path ---

    def fast(self) -> Generator[list[Item], None, int]:
        """Records parsed from a memory map, up to the offset it returns: where the library takes over."""
        try:
            mm = mmap.mmap(self.fp.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError):  # an empty file, or no memory map here
            return 0
        with mm:
            size = len(mm)
            if mm[:8] != MCAP0_MAGIC:
                return 0
            off = 8
            while True:
                parsed: Any = None
                try:
                    if off + 9 > size:
                        raise _Unsure("end of file")  # also a clean end without footer: the library says EndOfFile
                    opcode, length = _HEAD.unpack_from(mm, off)
                    start, end = off + 9, off + 9 + length
                    if length > _RECORD_LIMIT or end > size:
                        raise _Unsure("record runs past the end of the file")
                    if opcode == 7:  # MessageIndex, the commonest record: checked inline as in _skip_index
                        if length < 6 or 6 + -(-_U32.unpack_from(mm, start + 2)[0] // 16) * 16 > length:
                            raise _Unsure("message index fields do not fit its length")
                        off = end
                        continue
                    if opcode == Opcode.CHUNK:
                        parsed = self.parse_chunk(mm, start, length)
                    elif opcode == Opcode.CHUNK_INDEX:
                        _skip_index(opcode, mm, start, length)
                    elif opcode == Opcode.MESSAGE:
                        if length < 22:
                            raise _Unsure("short message")
                        parsed = None
                    elif opcode == Opcode.FOOTER:
                        return off  # the library reads the footer and the closing magic
                    elif opcode in _PARSERS:
                        parsed = _parse_rare(opcode, mm, start, length, exact=False)
                    else:
                        parsed = None  # unknown records are skipped, as the library does
                except Exception:  # _Unsure, or anything unforeseen: the library decides what this record is
                    return off
                # Validated: commit, nothing below raises.
                if opcode == Opcode.CHUNK:
                    assert isinstance(parsed, tuple)
                    self.commit_chunk(*parsed)
                    batch = self.chunk_done()
                    if batch:
                        yield batch
                elif opcode == Opcode.MESSAGE:
                    _, _, channel_id, _, log_time = _MSG.unpack_from(mm, off)
                    info = self.infos.get(channel_id, _MISS)
                    if info is _MISS:
                        info = self.info(channel_id, self.channels, self.schemas, self.infos)
                    if info is _NO_CHANNEL:
                        self.report.skipped["<no channel>"] += 1
                    elif info is not None:
                        self.pending.append((log_time, info, mm[off + 31 : end]))
                elif isinstance(parsed, Schema):
                    self.schemas[parsed.id] = parsed
                    self.infos.clear()
                elif isinstance(parsed, Channel):
                    self.channels[parsed.id] = parsed
                    self.infos.clear()
                elif isinstance(parsed, Metadata):
                    self.metadata(parsed)
                off = end

    def parse_chunk(self, mm: mmap.mmap, start: int, length: int) -> tuple[list[Item], int, Any]:
        """A chunk's wanted messages, its count of unknown-channel messages, and its channel/schema changes."""
        if length < 40:
            raise _Unsure("short chunk")
        _, _, uncompressed_size, _, clen = _CHUNK.unpack_from(mm, start)
        p = start + 32 + clen
        if p + 8 > start + length:
            raise _Unsure("short chunk")
        dlen = _U64.unpack_from(mm, p)[0]
        if p + 8 + dlen > start + length:
            raise _Unsure("chunk data runs past its record")
        if self.zstd is None and _zstandard is not None:
            self.zstd = _zstandard.ZstdDecompressor()
        d = _decompress(mm[start + 32 : start + 32 + clen], mm[p + 8 : p + 8 + dlen], uncompressed_size, self.zstd)
        channels, schemas, cache = self.channels, self.schemas, self.infos
        changed = False
        out: list[Item] = []
        no_channel = 0
        n = len(d)
        off = 0
        unpack_head, unpack_time = _MSG_HEAD.unpack_from, _U64.unpack_from
        get = cache.get
        info_of = self.info
        append = out.append
        # A record too short for the head, or one running past the chunk, raises or leaves off != n: either way
        # nothing of the chunk is committed and the library reads it.
        while off < n:
            opcode, length, channel_id = unpack_head(d, off)
            if opcode == 5:
                if length < 22:
                    raise _Unsure("short message")
                info = get(channel_id, _MISS)
                if info is not None:
                    if info is _MISS:
                        info = info_of(channel_id, channels, schemas, cache)
                    if info is _NO_CHANNEL:
                        no_channel += 1
                    elif info is not None:
                        append((unpack_time(d, off + 15)[0], info, d[off + 31 : off + 9 + length]))
            elif opcode == 3 or opcode == 4:
                if not changed:  # work on copies: nothing is committed before the whole chunk parsed
                    channels, schemas, cache, changed = dict(channels), dict(schemas), {}, True
                    get = cache.get
                record = _parse_rare(opcode, d, off + 9, length, exact=True)
                if isinstance(record, Schema):
                    schemas[record.id] = record
                else:
                    assert isinstance(record, Channel)
                    channels[record.id] = record
                cache.clear()
            off += 9 + length
        if off != n:
            raise _Unsure("record runs past the end of its chunk")
        return out, no_channel, (channels, schemas) if changed else None

    def commit_chunk(self, out: list[Item], no_channel: int, changes: Any) -> None:
        if changes is not None:
            self.channels, self.schemas = changes
            self.infos = {}
        if no_channel:
            self.report.skipped["<no channel>"] += no_channel
        self.pending.extend(out)


def read_metadata(path: str | Path) -> dict[str, str]:
    """The "roverd" metadata record (wall-clock anchor, version, config) of a file; {} when absent."""
    with open(path, "rb") as fp:
        try:
            records = list(SeekingReader(fp).iter_metadata())
        except Exception:  # no summary: read linearly
            records = []
            fp.seek(0)
            try:
                for record in StreamReader(fp, skip_magic=False).records:
                    if isinstance(record, Metadata):
                        records.append(record)
            except Exception:  # stop at the damage
                pass
    for record in records:
        if record.name == METADATA_NAME:
            return dict(record.metadata)
    return {}


def _read_file(path: Path, report: ReadReport, wanted: frozenset[str] | None) -> Iterator[list[Item]]:
    """The messages of one file (of the wanted topics, or all) in log-time order and in batches, recovering a
    killed writer's."""
    with open(path, "rb") as fp:
        starts = _chunk_start_times(fp)
        if starts is None:
            report.recovered.append(path)
            log.warning("event=log_recover path=%s reason=no_summary", path)
        yield from _FileScan(fp, path, report, starts, wanted).run()


def _file_items(path: Path, report: ReadReport, wanted: frozenset[str] | None) -> Iterator[Item]:
    """_read_file's messages one by one."""
    return chain.from_iterable(_read_file(path, report, wanted))


def read_raw(path: Path, report: ReadReport) -> Iterator[RawMessage]:
    """The undecoded messages of one file in log-time order, recovering a file whose writer was killed."""
    for log_time_ns, (topic, schema_name, encoding), data in _file_items(path, report, None):
        yield RawMessage(log_time_ns, topic, schema_name, encoding, data)


def read_log(
    path: str | Path | Sequence[str | Path],
    topics: Iterable[str] | None = None,
    *,
    report: ReadReport | None = None,
    types: Mapping[str, type] | None = None,
) -> Iterator[tuple[str, Any]]:
    """(topic, message) of a recording in log-time order; unknown topics and undecodable messages are skipped.

    path is a file, a rotated series' base name, a folder, or a list of files. Message types come from
    roverd.topics, then `types` (topic -> dataclass), then the schema name written in the file.
    """
    rep = report if report is not None else ReadReport()
    if isinstance(path, str | Path):
        files = log_files(path)
    else:
        files = [Path(p) for p in path]
    if not files:
        raise FileNotFoundError("no files to read")
    rep.files.extend(files)
    wanted = frozenset(topics) if topics is not None else None
    by_topic = dict(TOPIC_TYPES)
    if types:
        by_topic.update(types)
    by_schema = {codec(tp).name: tp for tp in by_topic.values()}
    merged: Iterator[Item]
    if len(files) == 1:
        # Dropping unwanted topics inside the file's scan gives the same order: its sorts are stable, by time.
        merged = _file_items(files[0], rep, wanted)
    else:
        # heapq.merge's order depends on every message's time, wanted or not: filter after merging.
        merged = heapq.merge(*(_file_items(f, rep, None) for f in files), key=_log_time)
    decoders: dict[Info, Callable[[bytes], Any] | bool] = {}  # False: not wanted, True: skipped (no type)
    skipped = rep.skipped
    for log_time_ns, info, data in merged:
        decode = decoders.get(info)
        if decode is None:
            decode = decoders[info] = _decoder(info, wanted, by_topic, by_schema)
        if decode is False:
            continue
        topic = info[0]
        if decode is True:
            skipped[topic] += 1
            continue
        try:
            msg = decode(data)
        except ValueError as exc:
            if skipped[topic] == 0:
                log.warning("event=log_decode_failed topic=%s error=%s", topic, exc)
            skipped[topic] += 1
            continue
        if rep.start_ns is None:
            rep.start_ns = log_time_ns
        rep.end_ns = log_time_ns
        rep.messages += 1
        yield topic, msg


def _decoder(
    info: Info, wanted: frozenset[str] | None, by_topic: Mapping[str, type], by_schema: Mapping[str, type]
) -> Callable[[bytes], Any] | bool:
    """How read_log treats a channel's messages: its codec's decode, False (not wanted) or True (skipped)."""
    topic, schema_name, encoding = info
    if wanted is not None and topic not in wanted:
        return False
    msg_type = by_topic.get(topic) or by_schema.get(schema_name)
    if msg_type is None or encoding != "json":
        return True
    return codec(msg_type).decoder
