"""Image/result pairing by stamp: order, late results, timeouts; the display queue."""
from overlay_nodes.render.sync import AUTO_MAX_AGE_S, DisplayQueue, StampMatcher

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


def test_a_timeout_given_to_one_expiry_overrides_the_matchers_own():
    m = StampMatcher(timeout_s=0.5)
    m.add_image(7, 'g', 0.0)
    assert m.expire(0.03, timeout_s=0.05) == []
    assert m.expire(0.06, timeout_s=0.05) == [(7, 'g', None)]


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


def _queue(max_age_s=0.1, hold_s=0.5):
    """Items are names: '+pose' has a pose, '-' had no result at all."""
    return DisplayQueue(max_age_s, hold_s, has_pose=lambda item: item.endswith('+pose'),
                        has_result=lambda item: not item.endswith('-'))


def _arrive(q, name, t):
    """A frame stamped and received at ``t``, released for drawing at once."""
    q.saw_image(t, t)
    q.put(name, arrived=t)


def test_a_display_that_keeps_up_draws_every_frame_in_order():
    q = _queue()
    taken = []
    for k in range(5):      # one frame at a time, some with a result but no pose
        _arrive(q, f'{k}' + ('+pose' if k % 2 else ''), k * 0.03)
        taken.append(q.take(now=k * 0.03 + 0.01))
    assert taken == [('0', 0, 0), ('1+pose', 0, 0), ('2', 0, 0), ('3+pose', 0, 0),
                     ('4', 0, 0)]
    assert q.take(now=1.0) == (None, 0, 0)


def test_no_frame_older_than_the_bound_is_drawn_and_the_newest_wins_when_behind():
    q = _queue(max_age_s=0.1)
    q.drawn(0.04, posed=True, now=0.0)                   # drawing takes 40 ms
    for k in range(4):
        _arrive(q, f'{k}+pose', k * 0.05)
    # At 0.21 s, frames 0 and 1 are older than 0.1 s; drawing 2 first would make 3 late.
    assert q.take(now=0.21) == ('3+pose', 3, 0)
    assert len(q) == 0
    _arrive(q, '4+pose', 0.3)
    q.saw_image(0.35, 0.35)                              # a newer frame, not yet ready
    assert q.take(now=0.45) == (None, 1, 0)              # too old, and not the newest
    _arrive(q, '5+pose', 0.5)
    _arrive(q, '6+pose', 0.5)
    assert q.take(now=0.5) == ('5+pose', 0, 0)           # time for both: both drawn
    assert q.take(now=0.54) == ('6+pose', 0, 0)


def test_the_newest_frame_is_drawn_however_old():
    """A stalled or ended stream: nothing newer comes, so its last frame is shown."""
    q = _queue(max_age_s=0.1)
    _arrive(q, '0+pose', 0.0)
    assert q.take(now=0.5) == ('0+pose', 0, 0)


def test_an_unposed_frame_is_skipped_for_a_newer_posed_one():
    q = _queue()
    for name in ['0', '1', '2+pose', '3']:              # 0 and 1: LOST, say
        _arrive(q, name, 0.0)
    assert q.take(now=0.01) == ('2+pose', 0, 2)
    assert q.take(now=0.02) == ('3', 0, 0)               # nothing newer: drawn, marked


def test_frames_without_a_result_are_held_while_poses_flow():
    q = _queue(max_age_s=0.1, hold_s=0.5)
    q.drawn(0.01, posed=True, now=1.0)
    _arrive(q, '5-', 1.02)                               # the stage skipped it
    assert q.take(now=1.03) == (None, 0, 0)              # the newest: held, not flashed
    _arrive(q, '6+pose', 1.04)
    assert q.take(now=1.05) == ('6+pose', 0, 1)          # a newer posed one: 5 dropped
    q.drawn(0.01, posed=True, now=1.06)
    _arrive(q, '7-', 1.07)
    assert q.take(now=1.08) == (None, 0, 0)              # held ...
    assert q.take(now=1.6) == ('7-', 0, 0)               # ... until nothing newer came
    _arrive(q, '8-', 1.7)
    _arrive(q, '9-', 1.71)
    assert q.take(now=1.72) == ('8-', 0, 0)              # 0.6 s without a pose: shown
    assert q.take(now=1.73) == ('9-', 0, 0)


def test_the_automatic_bound_follows_the_stream_and_the_drawing():
    q = _queue(max_age_s=0.0)
    for k in range(40):
        q.saw_image(k / 60, k / 60)
        q.drawn(0.02, posed=True, now=k / 60)
    assert abs(q.bound_s - (2 / 60 + 0.02)) < 1e-3
    assert abs(q.result_wait_s() - 2 / 60) < 1e-3
    for k in range(40):                                  # the stream slows to 30 fps
        q.saw_image(1 + k / 30, 1 + k / 30)
    q.saw_image(1 + 40 / 30, 3.0)                        # and a burst: late deliveries
    q.saw_image(1 + 41 / 30, 3.0)
    assert abs(q.bound_s - (2 / 30 + 0.02)) < 2e-3


def test_the_automatic_bound_waits_for_results_that_take_longer_than_two_periods():
    """Results 45 ms behind a 60 fps stream still reach the display; results that fall
    far behind do not drag the bound past its cap."""
    q = _queue(max_age_s=0.0)
    for k in range(40):
        q.saw_image(k / 60, k / 60)
        q.drawn(0.002, posed=True, now=k / 60)
    assert q.result_wait_s() < 0.04
    for _ in range(30):
        q.saw_result(0.045)
    assert abs(q.result_wait_s() - (0.045 + 1 / 60)) < 2e-3
    for _ in range(30):
        q.saw_result(0.4)
    assert abs(q.result_wait_s() - (AUTO_MAX_AGE_S - 2 * 0.002)) < 2e-3


def test_a_slow_drawing_shortens_the_wait_for_slow_results():
    """A frame drawn at the bound is done within the cap of its arrival: a composited
    frame's drawing (decoding, drawing, encoding) is part of its age when shown; the wait
    never falls below two periods."""
    q = _queue(max_age_s=0.0)
    for k in range(40):
        q.saw_image(k / 60, k / 60)
        q.drawn(0.015, posed=True, now=k / 60)
    for _ in range(30):
        q.saw_result(0.4)
    assert abs(q.bound_s + 0.015 - AUTO_MAX_AGE_S) < 2e-3
    for k in range(80):
        q.drawn(0.04, posed=True, now=1.0)
    assert abs(q.result_wait_s() - 2 / 60) < 2e-3


def test_the_matcher_remembers_when_released_images_arrived():
    m = StampMatcher(timeout_s=0.05)
    m.add_image(1, 'a', 10.0)
    assert m.expire(10.1) == [(1, 'a', None)]       # released without its result
    assert m.arrival(1) == 10.0 and m.arrival(2) is None
