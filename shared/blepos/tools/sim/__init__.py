"""blepos.tools.sim: a seeded radio simulator of the paper's experiment (docs/simulator.md).

Ghaffari Jadidi, Patel and Valls Miro (ICRA 2018) tracked a phone on a robot
in an office with BLE beacons; their data are not public. This package
simulates that set-up: the site (:mod:`.office`), motion
(:mod:`.trajectories`), propagation and the receiver (:mod:`.propagation`),
the calibration rounds of Sec. IV-A (:mod:`.calibration`) and the whole
experiment written as blepos files (:mod:`.scenario`). Pure numerics with an
explicit ``numpy.random.Generator``; only :func:`write_scenario` does I/O.
"""

from blepos.tools.sim.calibration import ROUNDS, CalibRound, calibration_rounds, calibration_site
from blepos.tools.sim.office import beacon_mounts, office_doors, office_site
from blepos.tools.sim.propagation import (
    Failure,
    LinkSample,
    RadioModel,
    ReadingTruth,
    ShadowField,
    receiver_scan_times,
    rician_fading_db,
    rician_log_mean_db,
    shadowing_field,
    simulate_links,
    simulate_scans,
)
from blepos.tools.sim.scenario import (
    DEFAULT_FAILURES,
    REALISTIC_RADIO,
    SCENARIOS,
    Scenario,
    make_scenario,
    scenario_radio,
    write_scenario,
)
from blepos.tools.sim.statistics import FLAT_TARGETS, TARGET_RANGES, classifier_auc, reading_statistics
from blepos.tools.sim.trajectories import clearance_m, path_length_m, patrol, random_walk, random_walks, roadmap, robot_trajectory

__all__ = [
    "DEFAULT_FAILURES",
    "FLAT_TARGETS",
    "REALISTIC_RADIO",
    "ROUNDS",
    "SCENARIOS",
    "TARGET_RANGES",
    "CalibRound",
    "Failure",
    "LinkSample",
    "RadioModel",
    "ReadingTruth",
    "Scenario",
    "ShadowField",
    "beacon_mounts",
    "calibration_rounds",
    "calibration_site",
    "classifier_auc",
    "clearance_m",
    "make_scenario",
    "office_doors",
    "office_site",
    "path_length_m",
    "random_walk",
    "random_walks",
    "reading_statistics",
    "receiver_scan_times",
    "rician_fading_db",
    "rician_log_mean_db",
    "roadmap",
    "scenario_radio",
    "patrol",
    "robot_trajectory",
    "shadowing_field",
    "simulate_links",
    "simulate_scans",
    "write_scenario",
]
