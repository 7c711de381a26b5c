"""Bag replay: what ingest publishes, with which stamps and when."""
import numpy as np
import pytest

from overlay_nodes import graph
from overlay_nodes.errors import BagError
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


def test_a_recorded_runs_own_outputs_are_not_replayed_into_a_new_run(small_surgery, tmp_path):
    """A bag that a run recorded holds the graph's outputs beside its input: replayed, the
    old poses and overlays would mix with the new run's. They are left out, each named;
    the input and the ground truth go as before."""
    bag, _, spec = small_surgery
    copy = tmp_path / 'run'
    pose_type = 'geometry_msgs/msg/PoseStamped'
    with bagio.BagWriter(copy) as out:
        for topic, msgtype, t_ns, raw in bagio.iter_messages(bag):
            out.add_topic(topic, msgtype)
            out.write_raw(topic, t_ns, raw)
            if topic == graph.GROUND_TRUTH.path:       # as a run's poses, recorded
                for name in (graph.POSE.path, '/left/registration/pose'):
                    out.add_topic(name, pose_type)
                    out.write_raw(name, t_ns, raw)
    replay = BagReplay(copy)
    assert set(replay.skipped()) == {graph.POSE.path, '/left/registration/pose'}
    assert not set(replay.skipped()) & set(replay.topics())
    sent = {m.topic for b in replay.batches() for m in b.messages}
    assert graph.POSE.path not in sent and '/left/registration/pose' not in sent
    assert {graph.COMPRESSED.path, graph.CAMERA_INFO.path, graph.GROUND_TRUTH.path} <= sent
    images = [b for b in replay.batches() if b.image_stamp_ns is not None]
    assert len(images) == spec.num_frames


def test_a_topic_of_two_message_types_is_refused_by_name(small_surgery, tmp_path):
    bag, _, _ = small_surgery
    copy = tmp_path / 'two'
    with bagio.BagWriter(copy) as out:
        for topic, msgtype, t_ns, raw in bagio.iter_messages(bag):
            out.add_topic(topic, msgtype)
            out.write_raw(topic, t_ns, raw)
        out._connections['odd'] = out._writer.add_connection(
            graph.GROUND_TRUTH.path, 'std_msgs/msg/String', typestore=bagio.typestore())
        out.write_raw('odd', t_ns + 1, bagio.serialize(
            bagio.typestore().types['std_msgs/msg/String'](data='x'), 'std_msgs/msg/String'))
    with pytest.raises(BagError, match=r'topic /ground_truth/pose holds two message types, '
                                       r'geometry_msgs/msg/PoseStamped and std_msgs/msg/String'):
        bagio.inspect_bag(copy)


def _copy_with(bag, path, extra):
    """The bag copied to ``path``, each ground-truth message also written as
    ``extra(raw) -> [(topic, msgtype, raw)]`` gives."""
    with bagio.BagWriter(path) as out:
        for topic, msgtype, t_ns, raw in bagio.iter_messages(bag):
            out.add_topic(topic, msgtype)
            out.write_raw(topic, t_ns, raw)
            if topic == graph.GROUND_TRUTH.path:
                for name, kind, data in extra(raw):
                    out.add_topic(name, kind)
                    out.write_raw(name, t_ns, data)
    return path


def test_a_pose_that_is_not_one_is_skipped_and_named_by_the_report(small_surgery, tmp_path):
    """A recorded pose with a NaN quaternion is one named, counted skip; the other
    frames' poses are read (it took the whole report down)."""
    from overlay_nodes.evaluation.runs import read_run
    bag, _, spec = small_surgery
    kind = 'geometry_msgs/msg/PoseStamped'
    first = []

    def poses(raw):
        msg = bagio.deserialize(raw, kind)
        if not first:
            first.append(bagio.stamp_ns(msg.header.stamp))
            msg.pose.orientation.x = float('nan')
        return [(graph.POSE.path, kind, bagio.serialize(msg, kind))]
    run = read_run(_copy_with(bag, tmp_path / 'run', poses))
    assert len(run.skipped) == 1 and run.skipped[0].startswith(
        f'{graph.POSE.path} at {first[0]} ns: pose has a non-unit or non-finite quaternion '
        '[nan, '), run.skipped
    assert sum(f.T_est is not None for f in run.frames) == spec.num_frames - 1


def test_a_ground_truth_of_another_type_is_refused_before_the_run(small_surgery, tmp_path):
    from overlay_nodes.launcher.plan import plan_graph
    bag, case, _ = small_surgery
    string = 'std_msgs/msg/String'
    odd = tmp_path / 'odd'
    with bagio.BagWriter(odd) as out:
        for topic, msgtype, t_ns, raw in bagio.iter_messages(bag):
            if topic == graph.GROUND_TRUTH.path:
                msgtype, raw = string, bagio.serialize(
                    bagio.typestore().types[string](data='x'), string)
            out.add_topic(topic, msgtype)
            out.write_raw(topic, t_ns, raw)
    with pytest.raises(BagError, match=r'/ground_truth/pose holds std_msgs/msg/String '
                                      r'messages, not geometry_msgs/msg/PoseStamped'):
        plan_graph(odd, case, record=tmp_path / 'rec')


@pytest.mark.parametrize('shift_s, message', [
    (None, r'1 of its \d+ images repeat an earlier stamp'),
    (-5.0, r'image 5 is stamped 4\.967 s before image 4 \(frames are ordered by their '
           r'stamps, which must increase\)')])
def test_image_stamps_that_repeat_or_go_back_are_refused(small_surgery, tmp_path, shift_s,
                                                         message):
    """Image 5 stamped as image 4, or 5 s before it: the stages pair frames by stamp and
    take the newest stamp for the newest frame (frames stamped 5 s ahead for a stretch
    ended a run early; 5 s behind, a second of frames went without a result)."""
    from overlay_nodes.launcher.plan import plan_graph
    bag, case, _ = small_surgery
    odd = tmp_path / 'odd'
    stamps = []
    with bagio.BagWriter(odd) as out:
        for topic, msgtype, t_ns, raw in bagio.iter_messages(bag):
            if topic == graph.COMPRESSED.path:
                msg = bagio.deserialize(raw, msgtype)
                stamps.append(bagio.stamp_ns(msg.header.stamp))
                if len(stamps) == 6:
                    moved = stamps[4] if shift_s is None else stamps[5] + round(shift_s * 1e9)
                    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(moved, 10 ** 9)
                    raw = bagio.serialize(msg, msgtype)
            out.add_topic(topic, msgtype)
            out.write_raw(topic, t_ns, raw)
    with pytest.raises(BagError, match=message):
        plan_graph(odd, case, record=tmp_path / 'rec')
