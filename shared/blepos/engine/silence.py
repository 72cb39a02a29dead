"""Which anchors an epoch did not hear though they are on the air (:class:`blepos.engine.measurement.Silence`).

A reading that is missing says something: the tag is probably too far from that anchor, or behind too
much, for its packets to rise above what the receivers report. The self-calibrating filters
(:attr:`blepos.engine.Engine.scores_silence`) score it as a censored reading, and self-calibration weighs
the path-loss exponents by it and takes the truncation bias out of the heard readings
(:mod:`blepos.engine.selfcal`): where most readings sit near the floor (a quiet tag, a large building),
the heard ones are the lucky strong ones. Three guards keep silence from pulling the cloud where it
should not go:

- an anchor counts as on the air only while some target heard it in the last ``window_s`` seconds of
  data time, so a gateway that is switched off, or a beacon whose battery is dead, soon stops counting;
- the floor is a low quantile of the levels the receivers did report (pooled over anchors), not a
  sensitivity from a data sheet: a receiver that reports weaker readings than expected only makes the
  term weaker;
- a scan misses packets even from a near anchor (duty cycles, collisions, a gateway that reports every
  few seconds): a reading above the floor is heard with probability ``hear``, so one silence costs a
  particle at most log(1 - hear). The rate is a fixed prior, not learned: from the traffic alone a low
  rate and a low level explain the silences equally well, and learning it lets the rate absorb the
  level's bias.

The state (last-heard times, the levels' histogram) lives in the tracker and is not kept across a
restart: silences count again once 200 readings are in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from blepos.engine.measurement import Silence

__all__ = ["AirTime", "SilenceSettings"]

_LO_DBM, _HI_DBM = -140, 20  # the histogram of heard levels, 1 dB bins


@dataclass(frozen=True)
class SilenceSettings:
    window_s: float = 120.0  # an anchor heard by any target this recently is on the air
    floor_quantile: float = 0.01  # of the heard levels: the weakest level the receivers report
    min_readings: int = 200  # heard readings before any silence counts
    hear: float = 0.8  # probability that a reading above the floor is heard


class AirTime:
    """The anchors' last-heard times and the levels heard, for ``n_anchors`` anchors (one tracker's)."""

    def __init__(self, n_anchors: int, settings: SilenceSettings | None = None):
        self.settings = settings or SilenceSettings()
        self.last_heard = np.full(n_anchors, -np.inf)
        self._hist = np.zeros(_HI_DBM - _LO_DBM + 1, np.int64)

    @property
    def floor_dbm(self) -> float | None:
        """The weakest level the receivers report (the histogram's low quantile, at the lower edge of its
        1 dB bin); None before ``min_readings`` readings."""
        n = int(self._hist.sum())
        if n < self.settings.min_readings:
            return None
        i = int(np.searchsorted(np.cumsum(self._hist), self.settings.floor_quantile * n, side="left"))
        return float(_LO_DBM + i) - 0.5

    def silence(self, t_s: np.ndarray, idx: np.ndarray, mask: np.ndarray) -> Silence | None:
        """The anchors each epoch (t_s (T,), its readings idx, mask (T, K)) did not hear though on the air;
        None when no epoch has one or the floor is not known yet."""
        floor = self.floor_dbm
        if floor is None:
            return None
        T = len(t_s)
        heard = np.zeros((T, len(self.last_heard)), bool)
        rows = np.broadcast_to(np.arange(T)[:, None], idx.shape)
        heard[rows[mask], idx[mask]] = True
        on_air = self.last_heard[None, :] >= np.asarray(t_s, float)[:, None] - self.settings.window_s
        silent = on_air & ~heard
        js = silent.sum(1)
        if not js.any():
            return None
        J = int(js.max())
        smask = np.arange(J)[None, :] < js[:, None]
        sidx = np.zeros((T, J), np.intp)
        sidx[smask] = np.nonzero(silent)[1]  # row-major: each epoch's silent anchors in order
        return Silence(sidx, smask, floor, np.full((T, J), self.settings.hear))

    def observe(self, t_s: np.ndarray, idx: np.ndarray, mask: np.ndarray, rssi_dbm: np.ndarray | None) -> None:
        """Take in the epochs' readings: their anchors' last-heard times and (with rssi_dbm) their levels."""
        if not mask.any():
            return
        t = np.broadcast_to(np.asarray(t_s, float)[:, None], idx.shape)[mask]
        np.maximum.at(self.last_heard, idx[mask], t)
        if rssi_dbm is not None:
            r = np.clip(np.round(rssi_dbm[mask]).astype(np.int64), _LO_DBM, _HI_DBM) - _LO_DBM
            self._hist += np.bincount(r, minlength=len(self._hist))
