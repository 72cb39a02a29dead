"""Key expressions: builders, wildcards, parser and the key-chunk rule."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError

from blepos.wire.keys import KINDS, KeyChunk, KeyChunks, KeyParseError, Keys, ParsedKey, chunk_problem, valid_chunk

CHUNK_ALPHABET = "".join(chr(c) for c in range(0x21, 0x7F) if chr(c) not in "/*$?#")
chunks = st.text(alphabet=CHUNK_ALPHABET, min_size=1, max_size=40).filter(lambda s: not s.startswith("@"))


def test_builders_follow_the_key_table():
    k = Keys(site="lab")
    assert k.scan("phone1") == "blepos/lab/scan/phone1"
    assert k.obs("t1") == "blepos/lab/obs/t1"
    assert k.los("t1") == "blepos/lab/los/t1"
    assert k.pose("t1") == "blepos/lab/pose/t1"
    assert k.model() == k.model_classifier() == "blepos/lab/model/classifier"
    assert k.calib("t1") == "blepos/lab/calib/t1"
    assert k.errors("ingest") == "blepos/lab/errors/ingest"
    assert k.alive("ingest", "a1") == "blepos/lab/alive/ingest/a1"
    assert k.health("b3") == "blepos/lab/health/b3"


def test_default_wildcards_and_double_star_forms():
    k = Keys(site="lab", prefix="acme/blepos")
    assert k.scan() == "acme/blepos/lab/scan/*"
    assert k.alive() == "acme/blepos/lab/alive/*/*"
    assert k.scan_all() == "acme/blepos/lab/scan/**"
    assert k.pose_all() == "acme/blepos/lab/pose/**"
    assert k.errors_all() == "acme/blepos/lab/errors/**"
    assert k.everything() == "acme/blepos/lab/**"
    for kind in KINDS:
        assert k.all(kind) == f"acme/blepos/lab/{kind}/**"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "q?", "#", "sp ace", "tab\t", "é", "@verbatim", "x" * 129])
def test_builders_refuse_invalid_ids(bad):
    with pytest.raises(ValueError):
        Keys(site="lab").scan(bad)


@pytest.mark.parametrize("site", ["", "a/b", "*", "x y"])
def test_invalid_site(site):
    with pytest.raises(ValueError):
        Keys(site=site)


@pytest.mark.parametrize("prefix", ["", "a//b", "/a", "a/", "*", "a/**", "x y"])
def test_invalid_prefix(prefix):
    with pytest.raises(ValueError):
        Keys(site="lab", prefix=prefix)


def test_parse_extracts_kind_and_chunks():
    k = Keys(site="lab")
    assert k.parse("blepos/lab/scan/phone1") == ("scan", ("phone1",))
    kind, (target,) = k.parse("blepos/lab/pose/robot-7")
    assert (kind, target) == ("pose", "robot-7")
    p = k.parse("blepos/lab/alive/ingest/a1")
    assert isinstance(p, ParsedKey) and p.kind == "alive" and p.rest == ("ingest", "a1")


@pytest.mark.parametrize(
    "key",
    [
        "blepos/other/scan/p1",  # other site
        "acme/lab/scan/p1",  # other prefix
        "blepos/lab/bogus/p1",  # unknown kind
        "blepos/lab/scan",  # missing chunk
        "blepos/lab/scan/p1/extra",  # one too many
        "blepos/lab/alive/ingest",  # alive takes two
        "blepos/lab/scan/*",  # wildcard is not an id
        "blepos/lab/scan/",  # empty chunk
        "blepos/lab",
    ],
)
def test_parse_rejects(key):
    with pytest.raises(KeyParseError):
        Keys(site="lab").parse(key)


def test_valid_chunk_rule():
    assert valid_chunk("beacon-01_A.b:c~")
    assert valid_chunk("x" * 128)
    assert not valid_chunk("x" * 129)
    assert not valid_chunk(3)
    for bad in ["", "/", "*", "$", "?", "#", " ", "\n", "\x7f", "ü", "a b", "@a"]:
        assert not valid_chunk(bad), bad
        assert chunk_problem(bad)
    assert valid_chunk("a@b")  # '@' only matters at the start


def test_keychunk_in_a_model_names_the_problem():
    class M(BaseModel):
        id: KeyChunk

    assert M(id="ok").id == "ok"
    with pytest.raises(ValidationError, match="must not contain '/'"):
        M(id="a/b")


def test_keychunks_in_a_model_checks_every_id_and_names_the_first_bad_one():
    class M(BaseModel):
        ids: KeyChunks = ()

    assert M(ids=["a", "b-1", "c@"]).ids == ("a", "b-1", "c@")
    assert M(ids=("a", "b-1", "c@")).ids == ("a", "b-1", "c@")  # again: the cached answer
    for bad, i, problem in [(("a", "b/c", "d*"), 1, "must not contain '/'"),
                            (("@x",), 0, "must not start with '@'"),
                            (("ok", "", "x"), 1, "must not be empty"),
                            (("ok", "sp ace"), 1, "must be printable ASCII"),
                            (("ok", "é"), 1, "must be printable ASCII"),
                            (("ok", "x" * 129), 1, "must be at most 128")]:
        with pytest.raises(ValidationError, match=f"at index {i}: {problem}"):
            M(ids=bad)
    with pytest.raises(ValidationError):
        M(ids=["a", 3])


@given(st.lists(st.one_of(chunks, st.text(max_size=5)), max_size=8))
def test_keychunks_accepts_a_tuple_exactly_when_every_id_is_a_keychunk(ids):
    class M(BaseModel):
        ids: KeyChunks = ()

    try:
        M(ids=ids)
        ok = True
    except ValidationError:
        ok = False
    assert ok == all(valid_chunk(c) for c in ids)


@given(chunks, chunks, chunks)
def test_build_then_parse_round_trips(site, a, b):
    k = Keys(site=site)
    for kind, n in KINDS.items():
        args = (a, b)[:n]
        assert k.parse(k.key(kind, *args)) == (kind, args)


@given(chunks)
def test_valid_chunks_are_canonical_zenoh_keys(c):
    key = Keys(site="lab").scan(c)
    assert str(zenoh.KeyExpr(key)) == key
    assert zenoh.KeyExpr(Keys(site="lab").scan_all()).intersects(zenoh.KeyExpr(key))
