"""Image/result pairing by stamp: order, late results, timeouts."""
from overlay_nodes.sync import StampMatcher

SEC = 1_000_000_000


def test_pairs_by_stamp_in_order_and_releases_skipped_frames():
    m = StampMatcher(timeout_s=0.5)
    assert m.add_image(1, 'a', 0.0) == []
    assert m.add_image(2, 'b', 0.01) == []
    assert m.add_image(3, 'c', 0.02) == []
    # The result of 3 arrives: 1 and 2 (skipped by the stage) go out unmatched first.
    assert m.add_result(3, 'r3', 0.03) == [(1, 'a', None), (2, 'b', None), (3, 'c', 'r3')]
    assert m.add_result(2, 'late', 0.04) == []          # too late, never re-shown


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
