"""Bag replay: what ingest publishes, with which stamps and when."""
import numpy as np

from overlay_nodes import graph
from overlay_nodes.io import bagio
from overlay_nodes.imaging import image_to_rgb
from overlay_nodes.io.replay import BagReplay, ReplaySettings


def test_compressed_bag_is_replayed_raw_with_stamped_camera_info(small_surgery):
    bag, _, spec = small_surgery
    replay = BagReplay(bag, ReplaySettings(rate=2.0))
    assert replay.images_total == spec.num_frames
    assert graph.IMAGE.path in replay.topics()
    images = [b for b in replay.batches() if b.image_stamp_ns is not None]
    assert len(images) == spec.num_frames
    first = images[1]
    by_topic = {m.topic: m for m in first.messages}
    raw = bagio.deserialize(by_topic[graph.IMAGE.path].raw, 'sensor_msgs/msg/Image')
    info = bagio.deserialize(by_topic[graph.CAMERA_INFO.path].raw,
                             'sensor_msgs/msg/CameraInfo')
    assert bagio.stamp_ns(raw.header.stamp) == first.image_stamp_ns
    assert bagio.stamp_ns(info.header.stamp) == first.image_stamp_ns
    assert image_to_rgb(raw).shape == (spec.height, spec.width, 3)
    assert graph.COMPRESSED.path in by_topic              # the recorded topic too
    due = np.array([b.due_s for b in images])
    assert np.allclose(np.diff(due), 1 / spec.fps / 2.0, atol=1e-6)   # rate 2


def test_raw_images_are_decoded_only_while_wanted(small_surgery):
    """As image_transport publishes only what is listened to: with nobody on the raw topic
    the compressed images go out undecoded; from the moment someone is, decoded too."""
    bag, _, spec = small_surgery
    wanted = [False]
    replay = BagReplay(bag, want_raw=lambda: wanted[0])
    kinds = []
    for batch in replay.batches():
        if batch.image_stamp_ns is None:
            continue
        kinds.append({m.topic for m in batch.messages})
        if len(kinds) == 10:
            wanted[0] = True
    assert len(kinds) == spec.num_frames
    without = {graph.COMPRESSED.path, graph.CAMERA_INFO.path}
    assert all(k == without for k in kinds[:10])
    assert all(k == without | {graph.IMAGE.path} for k in kinds[10:])


def test_start_offset_skips_the_beginning(small_surgery):
    bag, _, spec = small_surgery
    replay = BagReplay(bag, ReplaySettings(start_offset_s=1.0))
    images = [b for b in replay.batches() if b.image_stamp_ns is not None]
    assert abs(len(images) - (spec.num_frames - spec.fps)) <= 1
    assert images[0].due_s < 1e-6


def test_loop_replays_the_bag_again_one_frame_later(small_surgery):
    bag, _, spec = small_surgery
    replay = BagReplay(bag, ReplaySettings(loop=True, rate=10.0))
    images = []
    for batch in replay.batches():
        if batch.image_stamp_ns is not None:
            images.append(batch)
        if len(images) == spec.num_frames + 2:
            break
    lap2 = images[spec.num_frames]
    assert lap2.image_stamp_ns == images[0].image_stamp_ns      # recorded stamps again
    gap = lap2.due_s - images[spec.num_frames - 1].due_s
    assert 0 < gap < 2 / spec.fps / 10.0
