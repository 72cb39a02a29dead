"""Where the tests find the raw Kolakowski data set: the copy of the files they read in
tests/data/kolakowski_ble_calib2021 (CC BY 4.0, attribution in its NOTICE.md), or the folder
BLEPOS_KOLAKOWSKI_DIR names."""

from __future__ import annotations

import os
from pathlib import Path

KOLAKOWSKI_DIR = Path(os.environ.get("BLEPOS_KOLAKOWSKI_DIR",
                                     Path(__file__).resolve().parent / "data" / "kolakowski_ble_calib2021"))
