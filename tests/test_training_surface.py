"""`blepos train` samples the decision surface over the training readings only (clamped outside).

Reference: the training readings' own RSSI and distance ranges (the bundled
Kolakowski calibration recording), rounded out to the grid steps; with
``surface_domain="full"`` the default 0-30 m, -110..-30 dBm box.
"""

from __future__ import annotations

import numpy as np

from blepos.tools.demo import bundled
from blepos.wire.site import load_site
from blepos.core.surface import DEFAULT_DISTANCE_RANGE_M, DEFAULT_RSSI_RANGE_DBM
from blepos.engine.los_training import train_from_readings
from blepos.runtime.offline import readings_from_recording


def test_surface_covers_the_training_readings_only():
    site = load_site(bundled("site"))
    data = readings_from_recording(bundled("calibration"), site)
    model = train_from_readings(data, seed=0, max_train=200, log=lambda s: None, created_t_s=0.0)
    s = model.surface
    assert model.summary["surface_domain"] == "training"
    X = data.X
    # inside the data's range, rounded out by at most one grid step
    assert X[:, 0].min() - 0.5 <= s.rssi_grid.start <= X[:, 0].min()
    assert X[:, 0].max() <= s.rssi_grid.stop <= X[:, 0].max() + 0.5
    assert s.distance_grid.stop <= X[:, 1].max() + 0.1 < DEFAULT_DISTANCE_RANGE_M[1]
    # beyond the data the lookup is the edge value, not a GP extrapolation
    far = model.los_probability(np.array([-80.0]), np.array([25.0]))
    edge = model.los_probability(np.array([-80.0]), np.array([s.distance_grid.stop]))
    assert far == edge

    full = train_from_readings(data, seed=0, max_train=200, log=lambda s: None, created_t_s=0.0,
                               surface_domain="full")
    assert (full.surface.rssi_grid.start, full.surface.rssi_grid.stop) == DEFAULT_RSSI_RANGE_DBM
    assert (full.surface.distance_grid.start, full.surface.distance_grid.stop) == DEFAULT_DISTANCE_RANGE_M
