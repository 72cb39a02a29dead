"""Importers of public data sets into blepos site files and recordings (`blepos import NAME`).

Each importer keeps the data set's attribution and licence with everything it
writes. Available:

- :mod:`blepos.tools.datasets.kolakowski`: BLE RSS calibration data set in a
  furnished flat (M. Kolakowski, Sensors 21, 6270 (2021),
  doi:10.5281/zenodo.5457591, CC BY 4.0); gateway mode, 6 anchors, one tag.
"""

from __future__ import annotations

from blepos.tools.datasets.kolakowski import (
    DatasetError,
    geometric_labels,
    import_kolakowski,
    load_anchors,
    load_layout,
    load_reference_path,
    load_track,
    load_walls,
    los_share_per_anchor,
)

__all__ = [
    "DatasetError",
    "geometric_labels",
    "import_kolakowski",
    "load_anchors",
    "load_layout",
    "load_reference_path",
    "load_track",
    "load_walls",
    "los_share_per_anchor",
]
