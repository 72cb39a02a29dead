"""Where the tests find the raw Kolakowski data set (../shared beside the checkout), and the skip rule.

A checkout without ../shared (a user's clone) skips the tests on the raw files;
in CI (CI set, where shared/ is always beside the clone) they run, so a
missing data set fails. BLEPOS_KOLAKOWSKI_DIR points elsewhere.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

KOLAKOWSKI_DIR = Path(
    os.environ.get(
        "BLEPOS_KOLAKOWSKI_DIR",
        Path(__file__).resolve().parents[2] / "shared" / "datasets" / "kolakowski_ble_calib2021",
    )
)

needs_kolakowski = pytest.mark.skipif(
    not (KOLAKOWSKI_DIR / "anchors.csv").is_file() and not os.environ.get("CI"),
    reason=f"the raw Kolakowski data set (doi:10.5281/zenodo.5457591, CC BY 4.0) is not at {KOLAKOWSKI_DIR}: "
           "download it and set BLEPOS_KOLAKOWSKI_DIR to its folder (in CI it is always there, so this never skips)",
)
