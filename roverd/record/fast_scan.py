"""The fast path of the MCAP reader: records parsed with struct straight from a memory map of the file.

It gives exactly what `roverd.record.scan.FileScan` (the mcap library's StreamReader) gives, only sooner:
messages of unwanted topics are dropped by channel id before anything is built, and chunks are decompressed
with the same calls as the library. Whatever this parser is not sure to read exactly as the library does (a
torn or malformed record, an unknown compression, the footer) is handed over to the library from that record
on. `tests/test_record_reader_fast.py` holds the two paths equal; `read_log(..., fast=False)` reads with the
library alone.
"""

from __future__ import annotations

import io
import mmap
import struct
from collections.abc import Callable, Generator, Iterator
from operator import itemgetter
from typing import Any

# The chunk compressions the mcap library reads, decompressed with the same modules and calls it uses.
import lz4.frame as lz4_frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    DataEnd,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from roverd.record.scan import MCAP_MAGIC, MISS, NO_CHANNEL, FileScan, Item, chunk_start_times

Buffer = bytes | mmap.mmap

_RECORD_LIMIT = 4 * 2**30  # the mcap StreamReader's default record_size_limit
_HEAD = struct.Struct("<BQ")  # opcode, record length
_MSG = struct.Struct("<BQHIQ")  # opcode, length, channel id, sequence, log time: a Message record's head
_MSG_HEAD = struct.Struct("<BQH")  # opcode, length, channel id
_CHUNK = struct.Struct("<QQQII")  # message start/end time, uncompressed size and crc, compression length
_U32, _U64 = struct.Struct("<I"), struct.Struct("<Q")
_FOOTER_RECORD = 9 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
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
    if compression == b"zstd":
        out: bytes = zstd.decompress(data, max_output_size=uncompressed_size)
        return out
    if compression == b"lz4":
        out = lz4_frame.decompress(data)
        return out
    if compression == b"":
        return data
    raise _Unsure("compression the fast parser does not handle")


def fast_chunk_start_times(fp: Any) -> list[int] | None:
    """What `scan.chunk_start_times` gives, read with struct where sure; the mcap library decides otherwise."""
    try:
        return _summary_chunk_starts(fp)
    except Exception:  # _Unsure or anything unforeseen: the library decides
        return chunk_start_times(fp)


def _summary_chunk_starts(fp: Any) -> list[int] | None:
    """What _chunk_start_times gets from the mcap SeekingReader, read with struct; raises _Unsure when unsure."""
    with mmap.mmap(fp.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        size = len(mm)
        if mm[:8] != MCAP_MAGIC:
            raise _Unsure("no magic")  # SeekingReader reads it first
        off = size - _FOOTER_RECORD - len(MCAP_MAGIC)  # where SeekingReader looks for the footer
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


class FastFileScan(FileScan):
    """FileScan's messages, parsed from a memory map; from the first record it is unsure of, the library's."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.zstd: Any = None  # one decompressor, reused: its one-shot decompress keeps no state

    def run(self) -> Iterator[list[Item]]:
        """Every message of the file in batches, fast where possible; what came before damage is kept."""
        resume = yield from self.fast()
        yield from self.library(resume)
        self.pending.sort(key=itemgetter(0))
        yield self.pending

    # --- the fast path ---

    def fast(self) -> Generator[list[Item], None, int]:
        """Records parsed from a memory map, up to the offset it returns: where the library takes over."""
        try:
            mm = mmap.mmap(self.fp.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError):  # an empty file, or no memory map here
            return 0
        with mm:
            size = len(mm)
            if mm[:8] != MCAP_MAGIC:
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
                    info = self.infos.get(channel_id, MISS)
                    if info is MISS:
                        info = self.info(channel_id, self.channels, self.schemas, self.infos)
                    if info is NO_CHANNEL:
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
        if self.zstd is None:
            self.zstd = zstandard.ZstdDecompressor()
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
                info = get(channel_id, MISS)
                if info is not None:
                    if info is MISS:
                        info = info_of(channel_id, channels, schemas, cache)
                    if info is NO_CHANNEL:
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
