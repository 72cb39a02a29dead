"""Every filter spec gives the same poses as its reference output.

tests/data/engine_reference.npz was written by tests/engine_reference.py (same inputs, same seeds); a
refactoring of the engine, the tracker or the path-loss model that changes one number fails here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import engine_reference as ref

REFERENCE = np.load(Path(__file__).parent / "data" / "engine_reference.npz")


@pytest.fixture(scope="module")
def flat():
    return ref.flat_poses()


@pytest.fixture(scope="module")
def house():
    return ref.house_poses()


def test_the_reference_covers_every_accepted_spec():
    specs = ref.accepted_specs()
    assert len(specs) == 76
    assert {k for k in REFERENCE.files} == {f"flat|{s}" for s in specs} | {f"house|{s}" for s in ref.house_specs()}


@pytest.mark.parametrize("spec", ref.accepted_specs())
def test_flat_poses_are_bit_identical(flat, spec):
    np.testing.assert_array_equal(flat[f"flat|{spec}"], REFERENCE[f"flat|{spec}"])


@pytest.mark.parametrize("spec", ref.house_specs())
def test_two_floor_poses_are_bit_identical(house, spec):
    np.testing.assert_array_equal(house[f"house|{spec}"], REFERENCE[f"house|{spec}"])
