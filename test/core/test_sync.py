"""Image/result pairing by stamp: order, late results, timeouts; the display queue."""
from overlay_nodes.render.sync import DisplayQueue, StampMatcher

SEC = 1_000_000_000


def test_pairs_by_stamp_in_order_and_releases_skipped_frames():
    m = StampMatcher(timeout_s=0.5)
    assert m.add_image(1, 'a', 0.0) == []
    assert m.add_image(2, 'b', 0.01) == []
    assert m.add_image(3, 'c', 0.02) == []
    # The result of 3 arrives: 1 and 2 (skipped by the stage) go out unmatched first.
    assert m.add_result(3, 'r3', 0.03) == [(1, 'a', None), (2, 'b', None), (3, 'c', 'r3')]
    assert m.add_result(2, 'late', 0.04) == []          # too late, never re-shown
    assert m.late_results == 1


def test_result_before_image_and_timeout():
    m = StampMatcher(timeout_s=0.5)
    assert m.add_result(5, 'r5', 0.0) == []
    assert m.add_image(5, 'e', 0.01) == [(5, 'e', 'r5')]
    m.add_image(6, 'f', 0.02)
    assert m.expire(0.3) == []
    assert m.expire(0.6) == [(6, 'f', None)]
    assert m.pending == 0


def test_a_jump_back_in_time_starts_afresh():
    """A looped replay starts its stamps again: the next lap's frames are matched too."""
    m = StampMatcher(timeout_s=0.5)
    for s in range(5):
        m.add_image(s * SEC // 30 + 10 * SEC, f'a{s}', 0.0)
        assert m.add_result(s * SEC // 30 + 10 * SEC, f'r{s}', 0.0)
    assert m.add_image(SEC, 'b0', 1.0) == []           # 9 s back: a new lap
    assert m.add_result(SEC, 'q0', 1.0) == [(SEC, 'b0', 'q0')]
    assert m.jumps == 1
    assert m.add_image(SEC - 1, 'late', 1.0) == []     # a little back: just late
    assert m.jumps == 1


def _queue():
    return DisplayQueue(max_lag_s=0.25, has_pose=lambda item: item.endswith('+pose'))


def test_a_display_that_keeps_up_draws_every_frame_in_order():
    q = _queue()
    taken = []
    for k in range(5):      # one frame at a time, some without a pose
        q.put(f'{k}' + ('+pose' if k % 2 else ''), now=k * 0.03)
        taken.append(q.take(now=k * 0.03 + 0.01))
    assert taken == [('0', 0, 0), ('1+pose', 0, 0), ('2', 0, 0), ('3+pose', 0, 0),
                     ('4', 0, 0)]
    assert q.take(now=1.0) == (None, 0, 0)


def test_behind_the_display_jumps_to_the_newest_frame():
    q = _queue()
    for k in range(4):
        q.put(f'{k}+pose', now=k * 0.1)
    assert q.take(now=0.2) == ('0+pose', 0, 0)          # 0.2 s behind: still in order
    assert q.take(now=0.4) == ('3+pose', 2, 0)          # 0.3 s behind: 1 and 2 dropped
    assert len(q) == 0
    for k, name in enumerate(['4', '5+pose', '6', '7']):
        q.put(name, now=0.5 + k * 0.01)
    assert q.take(now=0.8) == ('5+pose', 1, 0)          # behind: to the newest posed one
    assert q.take(now=0.81) == ('7', 1, 0)              # still behind: to the newest


def test_an_unposed_frame_is_skipped_for_a_newer_posed_one():
    q = _queue()
    for name in ['0', '1', '2+pose', '3']:              # the stage skipped 0 and 1
        q.put(name, now=0.0)
    assert q.take(now=0.01) == ('2+pose', 0, 2)
    assert q.take(now=0.02) == ('3', 0, 0)               # nothing newer: drawn, marked
