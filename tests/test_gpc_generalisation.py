"""GPClassifier.fit(optimize=True) on calibration readings clustered at a few distances: the distance
lengthscale cannot fall below the spacing of the distinct distances, so a distance between the trained
ones is predicted from its neighbours instead of the prior mean.

The synthetic set follows the held-out case of issue 20: LOS/NLOS readings (a person between beacon and
receiver adds an exponential loss of 8 dB mean) at 1, 3 and 5 m for training, scored at 4 m, with mean
RSSI not monotone in distance (a fade at 3 m, as multipath makes one): without the bound the marginal
likelihood fits each distance on its own (lengthscale 0.9-1.2 m over three seeds). At one distance the
best possible ranking is by RSSI itself (the classes differ by a loss only), so the GP's AUC there is
compared with RSSI alone's (metrics.roc_auc, an independent Mann-Whitney count).
"""

from __future__ import annotations

import numpy as np

from blepos.core.gpc import GPClassifier, input_spacing
from blepos.core.metrics import roc_auc


MEAN_DBM = {1.0: -60.0, 3.0: -76.0, 4.0: -70.0, 5.0: -64.0}


def _readings(rng, distances, n_per):
    X, y = [], []
    for d in distances:
        los = rng.random(n_per) < 0.5
        r = MEAN_DBM[d] + rng.normal(0, 3.0, n_per) - np.where(los, 0.0, rng.exponential(8.0, n_per))
        X.append(np.column_stack([np.round(r), np.full(n_per, d)]))
        y.append(np.where(los, 1.0, -1.0))
    return np.vstack(X), np.concatenate(y)


def test_input_spacing_is_the_median_gap_of_distinct_values():
    X = np.array([[1.0, -60.0], [3.0, -61.0], [3.0, -64.0], [5.0, -60.0], [1.0, -70.0]])
    np.testing.assert_allclose(input_spacing(X), [2.0, np.median([3.0, 3.0, 1.0])])


def test_an_unseen_distance_between_trained_ones_ranks_like_rssi(seed):
    rng = np.random.default_rng(seed)
    X, y = _readings(rng, (1.0, 3.0, 5.0), 333)
    Xs, ys = _readings(rng, (4.0,), 600)
    clf = GPClassifier(mean=0.0, lengthscales=(5.0, 2.0), signal_std=1.0).fit(X, y, optimize=True)
    assert clf.lengthscales[1] >= 2.0 - 1e-9  # the bound: the distances are 2 m apart
    auc = roc_auc(ys, clf.predict_proba(Xs))
    auc_rssi = roc_auc(ys, Xs[:, 0])
    assert auc >= auc_rssi - 0.02 and auc >= 0.7, (auc, auc_rssi, clf.hyperparameters)
