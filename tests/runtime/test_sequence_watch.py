"""SequenceWatch on a counter back at 0 after a 15 and a silence: an ECU restart or a stalled
sender; the next sample tells (on schedule: restart; early: the stall's backlog), except in a
stream faster than real time, where a silence is a restart. One sample at a time and a batch
agree, also when the batch is cut between the two samples."""

from __future__ import annotations

import numpy as np
import pytest

from diagd.runtime.session import SequenceWatch

T = 0.02


def _stream(after: str):
    """Samples 0..39 on schedule (counter k % 16: 15 at 31), a 0.2 s silence, then counter 0
    and more at ``after``: 'schedule' (20 ms apart), 'burst' (1 ms apart, then on schedule),
    or the whole stream 'fast' (1 ms apart throughout)."""
    step = 0.001 if after == "fast" else T
    t = list(np.arange(32) * step)
    c = [k % 16 for k in range(32)]
    t0 = t[-1] + 0.2
    gaps = {"schedule": [T] * 10, "burst": [0.001] * 9 + [T], "fast": [0.001] * 10}[after]
    for k, g in enumerate(gaps):
        t.append(t0 if k == 0 else t[-1] + g)
        c.append(k % 16)
    return np.array(t), np.array(c)


def _stepped(t, c):
    w = SequenceWatch()
    return [k for k in range(len(t)) if w.step(float(t[k]), int(c[k]), T)[1]]


@pytest.mark.parametrize("after, want", [("schedule", [33]), ("burst", []), ("fast", [33])])
def test_the_sample_after_an_ambiguous_resume_decides(after, want):
    t, c = _stream(after)
    assert _stepped(t, c) == want
    for cut in (0, 32, 33, 40):  # batches cut before, at and after the resume
        w = SequenceWatch()
        a, ra = w.run(t[:cut], c[:cut], T)
        b, rb = w.run(t[cut:], c[cut:], T)
        assert ra + [cut + k for k in rb] == want, cut


def test_a_resume_on_0_that_does_not_continue_the_count_is_left_to_the_gap_rules():
    t, c = _stream("schedule")
    c[32:] = (c[32:] + 5) % 16  # the resume at 5, not 0: gaps.py's rules alone
    assert _stepped(t, c) == []
