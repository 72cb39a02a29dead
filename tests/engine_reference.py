"""Poses of every filter spec on fixed inputs, for tests/test_spec_reference.py.

``python tests/engine_reference.py tests/data/engine_reference.npz`` writes the fixture: the filters'
reference output. A refactoring must keep every spec's poses and covariances bit-identical for the same
seed; a change that alters the numbers on purpose regenerates the file, and its commit says why.

- flat: every spec the engine accepts, through the localizer's handler (``blepos eval``'s path) on the
  first 60 epochs of the bundled Kolakowski robot track with the bundled model (classifier specs get the
  classifier's los, the others the ingest's obs). Columns: t_s, x, y, cov (4), vx, vy, n_eff, #NLOS.
- house: each spec a two-floor site allows without a model (no walls, no radio map, no classifier), through
  the Tracker on 40 seeded synthetic epochs. Columns: t_s, mean (5), cov (4), floor probabilities (2).
"""

from __future__ import annotations

import itertools
import sys

import numpy as np

from blepos.engine import BASES, Engine, EngineParams, Geometry, parse_spec
from blepos.engine.model import Model
from blepos.engine.tracker import Epoch, Tracker
from blepos.runtime import offline
from blepos.tools.demo import bundled
from blepos.wire.keys import Keys
from blepos.wire.recording import read_recording
from blepos.wire.site import Anchor, Bounds, Floor, Site, load_site

FLAT_EPOCHS = 60
SEED = 3


def accepted_specs() -> list[str]:
    """Every base and option combination the spec parser accepts."""
    out = []
    for base, *opts in itertools.product(BASES, ["", "per-anchor"], ["", "wall-loss", "radio-map"], ["", "walls"],
                                         ["", "relative", "selfcal"], ["", "tuned"]):
        try:
            out.append(parse_spec("+".join([base, *(o for o in opts if o)])).name)
        except ValueError:
            pass
    return out


def house_site() -> Site:
    return Site(site_id="h", mode="gateway", bounds=Bounds(xmin_m=0, xmax_m=10, ymin_m=0, ymax_m=8),
                anchors=(Anchor(id="g1", x_m=1, y_m=1, z_m=1.5), Anchor(id="g2", x_m=9, y_m=1, z_m=2.0),
                         Anchor(id="g3", x_m=9, y_m=7, z_m=1.0), Anchor(id="u1", x_m=5, y_m=5, z_m=4.0),
                         Anchor(id="u2", x_m=1, y_m=7, z_m=4.5)),
                floors=(Floor(id="ground", z_min_m=0.0, z_max_m=3.0), Floor(id="up", z_min_m=3.0, z_max_m=6.0)),
                floor_attenuation_db=8.0)


def flat_poses() -> dict[str, np.ndarray]:
    site, model = load_site(bundled("site")), Model.load(bundled("model"))
    keys = Keys(site.site_id)
    obs, _ = offline.ingest_offline(read_recording(bundled("robot")), site, keys)
    obs = obs[:FLAT_EPOCHS]
    los = offline.annotate_offline(obs, model.los, site, keys)
    out = {}
    for s in accepted_specs():
        msgs = los if parse_spec(s).uses_classifier else obs
        poses = offline.localize_offline(msgs, site, keys, s, SEED, model=model)
        out["flat|" + s] = np.array([[p.t_s, p.x_m, p.y_m, *np.ravel(p.cov_xy_m2), p.vx_mps, p.vy_mps, p.n_eff,
                                      len(p.anchors_nlos)] for p in poses])
    return out


def house_specs() -> list[str]:
    return [s for s in accepted_specs()
            if not (parse_spec(s).uses_classifier or parse_spec(s).uses_map or parse_spec(s).base == "PFL-N")]


def house_poses() -> dict[str, np.ndarray]:
    house = house_site()
    rng = np.random.default_rng(11)
    K = len(house.anchors)
    epochs = []
    for i in range(40):
        k = np.sort(rng.choice(K, size=int(rng.integers(2, K + 1)), replace=False))
        epochs.append((float(i), k, rng.uniform(-90, -55, len(k))))
    pl = house.pathloss
    out = {}
    for s in house_specs():
        tr = Tracker.from_engine(Engine(s, EngineParams.from_site(house), Geometry.of_site(house)),
                                 np.random.default_rng(5))
        rows = []
        for t, k, r in epochs:
            z = pl.d0_m * 10 ** ((pl.a_dbm - r) / (10 * pl.gamma))
            res = tr.update([Epoch("tag", t, k, z, rssi_dbm=r)])[0]
            rows.append(np.concatenate([[res.t_s], res.mean, res.cov_xy.ravel(), res.floor_probs]))
        out["house|" + s] = np.array(rows)
    return out


if __name__ == "__main__":
    np.savez_compressed(sys.argv[1], **flat_poses(), **house_poses())
