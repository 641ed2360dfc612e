"""Reading roverd MCAP recordings back into (topic, message) pairs in log-time order.

Every file is read in one linear pass (the mcap library's StreamReader, chunk by chunk). For a complete file
the summary's chunk index says when no later chunk can hold an earlier message, so messages stream out in order
with bounded memory. A file without a usable summary (the writer was killed) is read as far as its records are
whole; damage at the tail (a half-written chunk) ends the read there, keeping every complete chunk before it,
and the messages are sorted at the end. A rotated recording (drive_0000.mcap, drive_0001.mcap, ...) is merged
into one stream.
"""

from __future__ import annotations

import bisect
import heapq
import logging
import math
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from roverd.record.schema import TOPIC_TYPES, codec
from roverd.record.writer import METADATA_NAME

log = logging.getLogger(__name__)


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


def _chunk_start_times(fp: Any) -> list[int] | None:
    """Each chunk's first log time in file order, from the summary; None when the file has no usable summary."""
    try:
        summary = SeekingReader(fp).get_summary()
    except Exception:  # any damage at the end means there is no usable footer/summary
        return None
    if summary is None:
        return None
    return [ci.message_start_time for ci in sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset)]


def _scan(fp: Any, path: Path, report: ReadReport, starts: list[int] | None) -> Iterator[RawMessage]:
    """Messages in log-time order (file order among equal times), in one linear pass over the file.

    With the chunk start times of the index, messages are yielded chunk by chunk as soon as no later chunk can
    hold an earlier one (memory stays bounded); without it (a killed writer) everything readable is sorted at
    the end. Damage ends the pass: what came before it is kept.
    """
    later_min: list[float] = []
    if starts is not None:
        later_min = [math.inf] * (len(starts) + 1)
        for i in range(len(starts) - 1, -1, -1):
            later_min[i] = min(starts[i], later_min[i + 1])
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    pending: list[RawMessage] = []
    meta_seen = False
    chunk_no = 0
    fp.seek(0)
    records = StreamReader(fp, skip_magic=False, emit_chunks=True).records

    def take(record: Any) -> None:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                report.skipped["<no channel>"] += 1
                return
            pending.append(_raw(schemas.get(channel.schema_id), channel, record))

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
            report.truncated[path] = f"{type(exc).__name__}: {exc}"
            break
        if isinstance(record, Metadata) and record.name == METADATA_NAME and not meta_seen:
            report.metadata.append(dict(record.metadata))
            meta_seen = True
        if isinstance(record, Chunk) and starts is not None:
            chunk_no += 1
            threshold = later_min[chunk_no] if chunk_no < len(later_min) else math.inf
            pending.sort(key=_log_time)  # stable, and nearly sorted already: cheap
            cut = bisect.bisect_right(pending, threshold, key=_log_time)
            yield from pending[:cut]
            del pending[:cut]
    pending.sort(key=_log_time)
    yield from pending


def _log_time(m: RawMessage) -> int:
    return m.log_time_ns


def _raw(schema: Schema | None, channel: Channel, message: Message) -> RawMessage:
    return RawMessage(
        log_time_ns=message.log_time,
        topic=channel.topic,
        schema_name=schema.name if schema is not None else "",
        encoding=channel.message_encoding,
        data=bytes(message.data),
    )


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


def read_raw(path: Path, report: ReadReport) -> Iterator[RawMessage]:
    """The undecoded messages of one file in log-time order, recovering a file whose writer was killed."""
    with open(path, "rb") as fp:
        starts = _chunk_start_times(fp)
        if starts is None:
            report.recovered.append(path)
            log.warning("event=log_recover path=%s reason=no_summary", path)
        yield from _scan(fp, path, report, starts)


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
    wanted = set(topics) if topics is not None else None
    by_topic = dict(TOPIC_TYPES)
    if types:
        by_topic.update(types)
    by_schema = {codec(tp).name: tp for tp in by_topic.values()}
    streams = [read_raw(f, rep) for f in files]
    merged = streams[0] if len(streams) == 1 else heapq.merge(*streams, key=lambda m: m.log_time_ns)
    for raw in merged:
        if wanted is not None and raw.topic not in wanted:
            continue
        msg_type = by_topic.get(raw.topic) or by_schema.get(raw.schema_name)
        if msg_type is None or raw.encoding != "json":
            rep.skipped[raw.topic] += 1
            continue
        try:
            msg = codec(msg_type).decode(raw.data)
        except ValueError as exc:
            if rep.skipped[raw.topic] == 0:
                log.warning("event=log_decode_failed topic=%s error=%s", raw.topic, exc)
            rep.skipped[raw.topic] += 1
            continue
        if rep.start_ns is None:
            rep.start_ns = raw.log_time_ns
        rep.end_ns = raw.log_time_ns
        rep.messages += 1
        yield raw.topic, msg
