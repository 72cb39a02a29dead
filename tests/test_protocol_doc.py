"""Every JSON example in docs/protocol.md is a valid message of the schema named above it, and
round-trips through the codec; every key kind of blepos.wire.keys is in its key table."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from blepos.wire import codec
from blepos.wire import schemas
from blepos.wire.keys import KINDS

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"
EXAMPLES = re.findall(r"<!-- schema: (\w+) -->\n```json\n(.*?)\n```", DOC.read_text(), re.S)


def test_examples_found():
    names = {n for n, _ in EXAMPLES}
    assert names == {"ScanReport", "PoseEstimate", "Observations", "LosObservations", "ClassifierModelInfo",
                     "CalibBatch", "ErrorReport", "ServiceStats", "BeaconHealth", "TruthPosition", "SelfCalEstimate"}


@pytest.mark.parametrize("name, text", EXAMPLES, ids=[f"{n}-{i}" for i, (n, _) in enumerate(EXAMPLES)])
def test_example_is_a_valid_message(name, text):
    cls = getattr(schemas, name)
    msg = codec.decode(cls, text.encode(), codec.ENCODING_JSON)
    assert codec.decode(cls, codec.encode(msg)) == msg


def test_key_table_names_every_kind():
    text = DOC.read_text()
    for kind in KINDS:
        assert f"blepos/{{site}}/{kind}/" in text, kind
