"""A recording written by a killed recorder and its successor is joined into one bag."""
import numpy as np

from overlay_nodes import graph
from overlay_nodes.io import bagio
from overlay_nodes.io.bag_segments import has_segments, join_segments, segment_path

TOPIC, TYPE = graph.COMPRESSED.path, 'sensor_msgs/msg/CompressedImage'


def _frame(i):
    types = bagio.typestore().types
    return types[TYPE](header=bagio.make_header(i * 10**8, 'cam'), format='jpeg',
                       data=np.full(150_000, i % 251, np.uint8))


def _record(path, frames):
    with bagio.BagWriter(path) as writer:
        for i in frames:
            writer.write(TOPIC, 10**18 + i * 10**8, _frame(i), TYPE)
            writer.write('/header', 10**18 + i * 10**8 + 1, bagio.make_header(i * 10**8, 'c'),
                         'std_msgs/msg/Header')


def _stamps(bag):
    return [bagio.stamp_ns(bagio.deserialize(raw, t).header.stamp)
            for topic, t, _, raw in bagio.iter_messages(bag) if topic == TOPIC]


def test_a_killed_segment_and_its_successor_become_one_bag(tmp_path):
    out = tmp_path / 'rec'
    _record(segment_path(out, 0), range(0, 40))
    _record(segment_path(out, 1), range(50, 70))
    assert not has_segments(tmp_path / 'none') and has_segments(out)
    # Cut the first as SIGKILL would: no summary, no metadata.yaml.
    mcap = next(out.glob('*.mcap'))
    mcap.write_bytes(mcap.read_bytes()[:int(mcap.stat().st_size * 0.6)])
    (out / 'metadata.yaml').unlink()

    report = join_segments(out)

    assert report.segments == 2 and report.cut_short == ['rec.mcap (EndOfFile)']
    assert sorted(p.name for p in out.iterdir()) == ['metadata.yaml', 'rec.mcap']
    stamps = _stamps(out)
    kept = [s for s in stamps if s < 50 * 10**8]
    # Whole chunks (1 MiB, about six frames) of the killed segment survive, in order,
    # and the successor's frames all follow.
    assert 15 <= len(kept) < 40 and kept == [i * 10**8 for i in range(len(kept))]
    assert stamps[len(kept):] == [i * 10**8 for i in range(50, 70)]
    info = bagio.inspect_bag(out, require_camera=False)
    assert info.topics['/header'][1] >= len(stamps) - 1    # a chunk may split a pair


def test_a_segment_without_data_adds_nothing(tmp_path):
    """A recorder killed while it started leaves a segment folder and no file."""
    out = tmp_path / 'rec'
    _record(out, range(3))
    (out / 'segment_1').mkdir()
    _record(segment_path(out, 2), range(10, 12))
    report = join_segments(out)
    assert report.segments == 2 and report.cut_short == []
    assert _stamps(out) == [i * 10**8 for i in (0, 1, 2, 10, 11)]
