"""A recording written by more than one recorder process, joined into one bag.

The first recorder of a run writes the bag ``OUT`` itself. A recorder that is killed
leaves its ``.mcap`` without a summary and the bag without ``metadata.yaml``; the
restarted recorder writes the next segment, ``OUT/segment_<k>/`` (a bag of its own).
At the end of the run :func:`join_segments` rewrites every message of every segment, in
log-time order, into one bag at ``OUT``. A segment cut short is read with mcap's stream
reader up to its last complete chunk (rosbags' writer keeps up to 1 MiB of messages in
memory before it writes a chunk: that much of a killed recorder's last second is lost).

Pure: no ROS; the message types come from :func:`overlay_nodes.io.bagio.typestore`.
"""
from __future__ import annotations

import heapq
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from rosbags.typesys import TypesysError

from .bagio import BagError, BagWriter

__all__ = ['segment_path', 'has_segments', 'join_segments', 'JoinReport']


def segment_path(out: str | Path, index: int) -> Path:
    """Where recorder process ``index`` (0 for the first, k after k restarts) writes."""
    out = Path(out)
    return out if index == 0 else out / f'segment_{index}'


def _segments(out: Path) -> list[Path]:
    """``OUT`` and its segment folders (``segment_<k>``, as :func:`segment_path` names
    them), in recording order."""
    extra = [p for p in out.glob('segment_*')
             if p.is_dir() and p.name.removeprefix('segment_').isdigit()]
    return [out] + sorted(extra, key=lambda p: int(p.name.removeprefix('segment_')))


def has_segments(out: str | Path) -> bool:
    out = Path(out)
    return out.is_dir() and len(_segments(out)) > 1


@dataclass
class JoinReport:
    segments: int = 0
    messages: int = 0
    cut_short: list[str] = field(default_factory=list)   # files read up to a truncation


def _messages(path: Path, report: JoinReport) -> Iterator[tuple[int, int, str, str, bytes]]:
    """``(log_time, order, topic, msgtype, data)`` of one mcap file, to its last complete
    record; ``order`` keeps equal log times in file order."""
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    n = 0
    with path.open('rb') as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record.name
                elif isinstance(record, Channel):
                    channels[record.id] = (record.topic, schemas.get(record.schema_id, ''))
                elif isinstance(record, Message) and record.channel_id in channels:
                    topic, msgtype = channels[record.channel_id]
                    n += 1
                    yield record.log_time, n, topic, msgtype, record.data
        except (McapError, EOFError, ValueError, OSError) as exc:
            report.cut_short.append(f'{path.name} ({type(exc).__name__})')


def join_segments(out: str | Path) -> JoinReport:
    """Rewrite the bag ``OUT`` and its segments into one bag at ``OUT``.

    A segment without an ``.mcap`` (a recorder killed while it started) adds nothing; a
    file that is not mcap at all is listed in ``cut_short`` and adds nothing either.

    Raises:
        BagError: the joined bag cannot be written (the segments are left as they were).
    """
    out = Path(out)
    report = JoinReport()
    files = []
    for seg in _segments(out):
        found = sorted(seg.glob('*.mcap'))
        files += found
        report.segments += bool(found)
    staging = out.with_name(f'.{out.name}.joining')   # the joined bag is named as OUT
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    joined = staging / out.name
    streams = [_messages(p, report) for p in files]
    try:
        with BagWriter(joined) as writer:
            for t_ns, _, topic, msgtype, data in heapq.merge(*streams,
                                                             key=lambda m: (m[0], m[1])):
                writer.add_topic(topic, msgtype)
                writer.write_raw(topic, t_ns, data)
                report.messages += 1
    except (TypesysError, KeyError, OSError) as exc:
        shutil.rmtree(staging, ignore_errors=True)
        raise BagError(f'cannot join the recording {out}: {exc}') from None
    parts = out.with_name(f'.{out.name}.segments')
    out.rename(parts)
    joined.rename(out)
    shutil.rmtree(parts)
    staging.rmdir()
    return report
