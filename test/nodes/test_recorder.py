"""The recorder's bag against the signals of a shutdown."""
import os
import signal

import pytest

pytest.importorskip('rclpy')
from overlay_nodes import graph  # noqa: E402
from overlay_nodes.io import bagio  # noqa: E402
from overlay_nodes.nodes.common import signals_held  # noqa: E402


def test_a_second_signal_while_the_bag_closes_does_not_cut_it_short(small_surgery, tmp_path):
    """A process group signalled while the launcher forwards the signal gives the
    recorder two: the second came while its bag was closing, and the bag was left with
    no footer and no metadata.yaml. Held off while it closes, the bag reads to its end;
    the handlers are back afterwards."""
    bag, _, spec = small_surgery
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    out = bagio.BagWriter(tmp_path / 'rec')
    for topic, msgtype, t_ns, raw in bagio.iter_messages(bag, [graph.COMPRESSED.path]):
        out.add_topic(topic, msgtype)
        out.write_raw(topic, t_ns, raw)
    with signals_held():
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGTERM)
        out.close()
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    assert (tmp_path / 'rec' / 'metadata.yaml').is_file()
    info = bagio.inspect_bag(tmp_path / 'rec', require_camera=False)
    assert info.topics[graph.COMPRESSED.path][1] == spec.num_frames
