"""blepos.tracker: several targets of different reading counts filtered in one update."""

from __future__ import annotations

import numpy as np

from blepos import pf
from blepos.surface import Grid
from blepos.tracker import Epoch, Tracker

ANCHORS = np.array([[0.0, 0.0, 2.5], [10.0, 0.0, 2.5], [0.0, 10.0, 2.5], [10.0, 10.0, 2.5]])
GRID = Grid(0.0, 20.0, 41)


def _epoch(tid, t, idx, p_const):
    """Readings of anchors idx whose LOS curves are constant (p_const per reading): the NLOS set does
    not depend on where the estimate lands."""
    idx = np.asarray(idx)
    curves = np.repeat(np.asarray(p_const, float)[:, None], GRID.n, axis=1)
    return Epoch(tid, t, idx, np.full(len(idx), 5.0), curves, GRID)


def test_nlos_sets_of_targets_with_different_reading_counts():
    cfg = pf.make_config("PFG-C", n_particles=50, p_los=0.5)
    tr = Tracker(cfg, ANCHORS, (0.0, 10.0, 0.0, 10.0), np.random.default_rng(0))
    for t in (0.0, 1.0):  # a new target, then an update of known ones
        res = tr.update([_epoch("a", t, [0, 1, 2, 3], [0.9, 0.1, 0.2, 0.8]),
                         _epoch("b", t, [3, 1], [0.3, 0.7]),
                         _epoch("c", t, [2], [0.95])])
        assert [r.target_id for r in res] == ["a", "b", "c"]
        assert [sorted(r.nlos_idx.tolist()) for r in res] == [[1, 2], [3], []]
        assert all(r.classified for r in res)
        # the estimate stays inside the floor (the bounds term) and its covariance is PSD
        for r in res:
            assert 0.0 <= r.mean[0] <= 10.0 and 0.0 <= r.mean[2] <= 10.0
            assert np.all(np.linalg.eigvalsh(r.cov_xy) >= -1e-12)
