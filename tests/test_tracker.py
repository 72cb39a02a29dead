"""blepos.engine.tracker: several targets of different reading counts filtered in one update."""

from __future__ import annotations

import numpy as np

from blepos.core import pf
from blepos.core.surface import Grid
from blepos.engine.tracker import Epoch, Tracker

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


def test_the_particle_pool_keeps_each_target_apart_through_growth_and_eviction():
    # 40 targets (the pool grows from 16 slots twice), one evicted and its slot reused by a newcomer:
    # each target's cloud is updated only by its own epochs, a newcomer starts from the uniform prior,
    # and a cloud that is not in an update stays exactly as it was
    cfg = pf.make_config("PFG", n_particles=30)
    tr = Tracker(cfg, ANCHORS, (0.0, 10.0, 0.0, 10.0), np.random.default_rng(1))
    ids = [f"t{i}" for i in range(40)]
    tr.update([_epoch(t, 0.0, [0, 1, 2], [1.0, 1.0, 1.0]) for t in ids])
    assert len(tr) == 40 and tr.last_t("t7") == 0.0 and tr.last_t("nobody") is None
    before = {t: tr.particles(t) for t in ids}
    tr.update([_epoch("t5", 1.0, [0, 3], [1.0, 1.0])])
    assert tr.last_t("t5") == 1.0 and tr.last_t("t6") == 0.0
    for t in ids:
        X, lw = tr.particles(t)
        same = np.array_equal(X, before[t][0]) and np.array_equal(lw, before[t][1])
        assert same == (t != "t5"), t
    tr.evict("t9")
    assert "t9" not in tr and len(tr) == 39
    tr.update([_epoch("new", 2.0, [1], [1.0])])
    X, lw = tr.particles("new")
    assert "new" in tr and len(tr) == 40 and tr.last_t("new") == 2.0
    # the uniform prior over the bounds plus one step of the process noise, nothing of t9's cloud
    assert not np.array_equal(X, before["t9"][0]) and X[:, 0].min() < 2.0 and X[:, 0].max() > 8.0
    # out-of-order epochs never move a target's time back
    tr.update([_epoch("t5", 0.5, [0], [1.0])])
    assert tr.last_t("t5") == 1.0


def test_an_update_larger_than_max_group_is_the_same_as_its_parts_filtered_one_after_the_other():
    # Tracker.max_group bounds the targets of one vectorised step: an update of 7 targets with a
    # bound of 3 must equal the three updates [0:3], [3:6], [6:7] on a twin tracker with the same
    # seed, result for result (a chunk's results matched to the wrong epochs fails here)
    cfg = pf.make_config("PFG-C", n_particles=40, p_los=0.5)
    rng_p = np.random.default_rng(5)
    epochs = [_epoch(f"t{i}", 0.0, sorted(rng_p.choice(4, size=1 + i % 4, replace=False)),
                     rng_p.uniform(0.0, 1.0, 1 + i % 4)) for i in range(7)]
    chunked = Tracker(cfg, ANCHORS, (0.0, 10.0, 0.0, 10.0), np.random.default_rng(2))
    chunked.max_group = 3
    parts = Tracker(cfg, ANCHORS, (0.0, 10.0, 0.0, 10.0), np.random.default_rng(2))
    got = chunked.update(epochs)
    want = parts.update(epochs[0:3]) + parts.update(epochs[3:6]) + parts.update(epochs[6:7])
    assert [r.target_id for r in got] == [e.target_id for e in epochs]
    for g, w in zip(got, want):
        assert g.target_id == w.target_id
        np.testing.assert_array_equal(g.mean, w.mean)
        np.testing.assert_array_equal(g.nlos_idx, w.nlos_idx)
    for e in epochs:
        np.testing.assert_array_equal(chunked.particles(e.target_id)[0], parts.particles(e.target_id)[0])
    # and it differs from one step of all 7 (the chunks really are separate steps)
    whole = Tracker(cfg, ANCHORS, (0.0, 10.0, 0.0, 10.0), np.random.default_rng(2))
    assert not np.array_equal(whole.update(epochs)[6].mean, got[6].mean)
