"""The runtime's batching policy (blepos.bus.BatchPolicy): when a worker lets samples gather.

Pure decisions from the busy share; the live effect is measured by `blepos bench soak`.
"""

from __future__ import annotations

import pytest

from blepos.bus import BatchPolicy


def test_idle_linger_only_without_a_busy_linger():
    p = BatchPolicy(linger_s=0.003)
    assert p.wait_s(0.99, idle=True) == 0.003 and p.wait_s(0.99, idle=False) == 0.0
    assert not p.loaded and p.switches == 0


def test_loaded_mode_switches_on_high_and_off_low_with_hysteresis():
    p = BatchPolicy(linger_s=0.003, busy_linger_s=0.015, on_above=0.8, off_below=0.25)
    assert p.wait_s(0.5, idle=False) == 0.0 and not p.loaded
    assert p.wait_s(0.85, idle=False) == 0.015 and p.loaded  # on above 0.8
    # batching lowers the busy share; between the thresholds the mode holds (one threshold would flap)
    for busy in (0.6, 0.4, 0.3, 0.25):
        assert p.wait_s(busy, idle=False) == 0.015 and p.loaded
    assert p.wait_s(0.2, idle=True) == 0.003 and not p.loaded  # off below 0.25: back to the idle linger
    assert p.wait_s(0.7, idle=False) == 0.0 and p.switches == 2


def test_thresholds_must_leave_a_gap():
    with pytest.raises(ValueError, match="off_below < on_above"):
        BatchPolicy(0.0, 0.01, on_above=0.5, off_below=0.5)
