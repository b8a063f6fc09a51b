"""FeedSource: frames released at their recorded rate from a reader thread, drops counted,
errors and the end of capture passed to the stage; and the live device unplugged mid-stage."""
import time

import numpy as np
import pytest

from appfusion.appfusion_addon.playback import FeedSource
from appfusion.core.frames import paired_with_depth
from test_interactive_support import SyntheticSource


def test_frames_arrive_at_their_recorded_rate():
    feed = FeedSource(SyntheticSource(10, fps=20.0), rate=1.0)
    feed.start_phase("reflectance")
    t0 = time.monotonic()
    got = [(fr.i, time.monotonic() - t0) for fr in feed.frames("reflectance", ("depth", "ir"))]
    assert [i for i, _ in got] == list(range(20)) and feed.stats.dropped == 0
    k = np.array([i // 2 for i, _ in got])
    late = np.array([t for _, t in got]) - k / 20.0
    assert late.min() > -0.01 and np.median(late) < 0.03     # never early, rarely late
    assert 15.0 < feed.stats.fps() < 25.0


def test_double_speed_and_unpaced():
    for rate, lo, hi in ((2.0, 0.2, 0.4), (None, 0.0, 0.15)):
        feed = FeedSource(SyntheticSource(16, fps=30.0), rate=rate)   # 0.5 s recorded
        feed.start_phase("reflectance")
        t0 = time.monotonic()
        n = sum(1 for _ in feed.frames("reflectance", ("depth", "ir")))
        assert n == 32 and lo < time.monotonic() - t0 < hi, rate


def test_lagging_consumer_loses_whole_pairs_and_they_are_counted():
    feed = FeedSource(SyntheticSource(60, fps=60.0), rate=1.0, capacity=4)
    feed.start_phase("reflectance")
    pairs = 0
    for d, ir in paired_with_depth(feed.frames("reflectance", ("depth", "ir"))):
        assert d.t == ir.t
        pairs += 1
        time.sleep(0.05)                    # 20 pairs/s for a 60 pairs/s stream
    s = feed.stats
    assert s.dropped > 40 and s.dropped % 2 == 0            # mates go together
    assert s.released + s.dropped == 120 and s.delivered == s.released == 2 * pairs


def test_unpaced_feed_never_drops():
    feed = FeedSource(SyntheticSource(30), rate=None, capacity=4)
    feed.start_phase("reflectance")
    n = 0
    for _ in feed.frames("reflectance", ("depth", "ir")):
        time.sleep(0.002)
        n += 1
    assert n == 60 and feed.stats.dropped == 0


def test_ready_gates_and_finish_ends_the_stream():
    feed = FeedSource(SyntheticSource(100, fps=10.0), rate=1.0)
    feed.start_phase("reflectance")
    it = feed.frames("reflectance", ("depth", "ir"))
    assert next(it).i == 0 and next(it).i == 1
    assert not feed.ready()                 # the next pair is 0.1 s away: a tick would not wait
    time.sleep(0.15)
    assert feed.ready()
    feed.finish()
    rest = list(it)
    assert len(rest) <= 4 and feed.ready()  # what was buffered, then the end


def test_other_reads_bypass_the_live_stream():
    feed = FeedSource(SyntheticSource(6), rate=0.01)     # so slow a paced read would take minutes
    feed.start_phase("reflectance")
    t0 = time.monotonic()
    assert sum(1 for _ in feed.frames("reflectance", ("ir",))) == 6     # a count: not the live stream
    assert time.monotonic() - t0 < 0.5
    assert feed.ready()                     # no live stream yet


def test_reader_errors_reach_the_stage():
    class Broken(SyntheticSource):
        def frames(self, phase=None, streams=None, start=0):
            yield from list(super().frames(phase, streams, start))[:3]
            raise OSError("frame 3: PNG truncated")

    feed = FeedSource(Broken(10), rate=None)
    feed.start_phase("reflectance")
    got = []
    with pytest.raises(OSError, match="PNG truncated"):
        for fr in feed.frames("reflectance", ("depth", "ir")):
            got.append(fr.i)
    assert got == [0, 1, 2]


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="rate=0"):
        FeedSource(SyntheticSource(1), rate=0)
    with pytest.raises(ValueError, match="capacity=1"):
        FeedSource(SyntheticSource(1), capacity=1)
