"""Reading roverd MCAP recordings back into (topic, message) pairs in log-time order.

A rotated recording (drive_0000.mcap, drive_0001.mcap, ...) is merged into one stream. Each file is read by
`roverd.record.fast_scan` (records parsed with struct from a memory map, JSON decoded by the codecs' fast path)
unless the caller asks for `fast=False`: the reference, the mcap library's StreamReader (`roverd.record.scan`)
and the codecs' general decode. Both give the same messages and the same report; the fast one sooner.
"""

from __future__ import annotations

import heapq
import logging
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from itertools import chain
from operator import itemgetter
from pathlib import Path
from typing import Any

from mcap.reader import SeekingReader
from mcap.records import Metadata
from mcap.stream_reader import StreamReader

from roverd.record.fast_scan import FastFileScan, fast_chunk_start_times
from roverd.record.scan import FileScan, Info, Item, ReadReport, chunk_start_times
from roverd.record.schema import METADATA_NAME, TOPIC_TYPES, codec

log = logging.getLogger(__name__)

__all__ = ["RawMessage", "ReadReport", "log_files", "log_span_s", "read_log", "read_metadata", "read_raw"]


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


_log_time = itemgetter(0)


def _read_file(path: Path, report: ReadReport, wanted: frozenset[str] | None, fast: bool) -> Iterator[list[Item]]:
    """The messages of one file (of the wanted topics, or all) in log-time order and in batches, recovering a
    killed writer's; `fast` chooses the fast parser, else the mcap library alone."""
    with open(path, "rb") as fp:
        starts = fast_chunk_start_times(fp) if fast else chunk_start_times(fp)
        if starts is None:
            report.recovered.append(path)
            log.warning("event=log_recover path=%s reason=no_summary", path)
        scan = FastFileScan if fast else FileScan
        yield from scan(fp, path, report, starts, wanted).run()


def _file_items(path: Path, report: ReadReport, wanted: frozenset[str] | None, fast: bool) -> Iterator[Item]:
    """_read_file's messages one by one."""
    return chain.from_iterable(_read_file(path, report, wanted, fast))


def read_raw(path: Path, report: ReadReport, *, fast: bool = True) -> Iterator[RawMessage]:
    """The undecoded messages of one file in log-time order, recovering a file whose writer was killed.

    fast=False reads with the mcap library alone (the reference the fast parser is tested against).
    """
    for log_time_ns, (topic, schema_name, encoding), data in _file_items(path, report, None, fast):
        yield RawMessage(log_time_ns, topic, schema_name, encoding, data)


def read_log(
    path: str | Path | Sequence[str | Path],
    topics: Iterable[str] | None = None,
    *,
    report: ReadReport | None = None,
    types: Mapping[str, type] | None = None,
    fast: bool = True,
) -> Iterator[tuple[str, Any]]:
    """(topic, message) of a recording in log-time order; unknown topics and undecodable messages are skipped.

    path is a file, a rotated series' base name, a folder, or a list of files. Message types come from
    roverd.topics, then `types` (topic -> dataclass), then the schema name written in the file. fast=False
    reads with the mcap library alone and decodes with the codecs' general path: the reference, slower.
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
        merged = _file_items(files[0], rep, wanted, fast)
    else:
        # heapq.merge's order depends on every message's time, wanted or not: filter after merging.
        merged = heapq.merge(*(_file_items(f, rep, None, fast) for f in files), key=_log_time)
    decoders: dict[Info, Callable[[bytes], Any] | bool] = {}  # False: not wanted, True: skipped (no type)
    skipped = rep.skipped
    for log_time_ns, info, data in merged:
        decode = decoders.get(info)
        if decode is None:
            decode = decoders[info] = _decoder(info, wanted, by_topic, by_schema, fast)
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
    info: Info, wanted: frozenset[str] | None, by_topic: Mapping[str, type], by_schema: Mapping[str, type],
    fast: bool,
) -> Callable[[bytes], Any] | bool:
    """How read_log treats a channel's messages: its codec's decode (fast or general), False (not wanted) or True
    (skipped)."""
    topic, schema_name, encoding = info
    if wanted is not None and topic not in wanted:
        return False
    msg_type = by_topic.get(topic) or by_schema.get(schema_name)
    if msg_type is None or encoding != "json":
        return True
    c = codec(msg_type)
    return c.decoder if fast else c.decode_general
