"""Site files (YAML/JSON, errors naming the field) and wall geometry."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blepos.core import geometry
from blepos.wire.site import Site, SiteError, load_site, parse_site, save_site

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "site-example.yaml"


def site_dict(**kw):
    d = {
        "site_id": "lab",
        "mode": "receiver",
        "bounds": {"xmin_m": 0, "xmax_m": 10, "ymin_m": 0, "ymax_m": 5},
        "anchors": [
            {"id": "b1", "x_m": 0, "y_m": 0, "z_m": 2},
            {"id": "b2", "x_m": 10, "y_m": 0, "z_m": 2},
            {"id": "b3", "x_m": 5, "y_m": 5, "z_m": 2, "pathloss": {"a_dbm": -70, "gamma": 2.0, "d0_m": 1.0, "sigma_db": 3.0}},
        ],
        "walls": [{"x1_m": 5, "y1_m": 0, "x2_m": 5, "y2_m": 4, "attenuation_db": 5.0}],
        "receiver_height_m": 1.2,
    }
    d.update(kw)
    return d


def write(tmp_path, d, name="site.yaml"):
    import yaml

    p = tmp_path / name
    p.write_text(json.dumps(d) if name.endswith(".json") else yaml.safe_dump(d))
    return p


def test_example_site_loads():
    site = load_site(EXAMPLE)
    assert site.site_id == "office-demo" and len(site.anchors) == 4
    assert site.anchor_positions().shape == (4, 3)
    assert site.pathloss_for("b04").a_dbm == -68.0
    assert site.pathloss_for("b01") == site.pathloss


@pytest.mark.parametrize("name", ["site.yaml", "site.yml", "site.json"])
def test_load_yaml_and_json(tmp_path, name):
    site = load_site(write(tmp_path, site_dict(), name))
    assert site.anchor_index() == {"b1": 0, "b2": 1, "b3": 2}
    np.testing.assert_array_equal(site.anchor_positions(), [[0, 0, 2], [10, 0, 2], [5, 5, 2]])
    assert site.anchor("b3").pathloss.gamma == 2.0
    assert all(a.role == "beacon" for a in site.anchors)  # filled from mode
    assert site.pathloss.a_dbm == -64.53 and site.receiver_height_m == 1.2
    assert site.walls_array().shape == (1, 4)


@pytest.mark.parametrize("name", ["out.yaml", "out.json"])
def test_save_then_load_is_identity(tmp_path, name):
    site = Site.model_validate(site_dict(attribution="test data"))
    save_site(site, tmp_path / name)
    assert load_site(tmp_path / name) == site


def _error(tmp_path, d, name="site.yaml"):
    p = write(tmp_path, d, name)
    with pytest.raises(SiteError) as info:
        load_site(p)
    msg = str(info.value)
    assert str(p) in msg
    return msg


@pytest.mark.parametrize("name", ["site.yaml", "site.json"])
def test_errors_name_the_field(tmp_path, name):
    d = site_dict()
    d["anchors"][2]["x_m"] = "left"
    assert "anchors.2.x_m: Input should be a valid number" in _error(tmp_path, d, name)


def test_more_field_errors(tmp_path):
    assert "bounds: Value error, xmin_m (10.0) must be less than xmax_m (0.0)" in _error(
        tmp_path, site_dict(bounds={"xmin_m": 10, "xmax_m": 0, "ymin_m": 0, "ymax_m": 5})
    )
    d = site_dict()
    d["anchors"][1]["id"] = "b1"
    assert "duplicate anchor id 'b1' at anchors.0 and anchors.1" in _error(tmp_path, d)
    d = site_dict()
    d["anchors"][0]["role"] = "gateway"
    assert "anchors.0 ('b1') has role 'gateway'" in _error(tmp_path, d)
    d = site_dict()
    d["walls"][0]["attenuation_db"] = -1
    assert "walls.0.attenuation_db" in _error(tmp_path, d)
    d = site_dict()
    d["walls"][0].update(x2_m=5, y2_m=0)
    assert "walls.0: Value error, wall has zero length" in _error(tmp_path, d)
    assert "site_id: Value error, invalid id 'my lab'" in _error(tmp_path, site_dict(site_id="my lab"))
    assert "colour: Extra inputs are not permitted" in _error(tmp_path, site_dict(colour="blue"))
    assert "anchors.1.z_m: Field required" in _error(
        tmp_path, site_dict(anchors=[{"id": "a", "x_m": 0, "y_m": 0, "z_m": 1}, {"id": "b", "x_m": 0, "y_m": 0}])
    )
    assert "anchors.0.pathloss.gamma" in _error(
        tmp_path, site_dict(anchors=[{"id": "a", "x_m": 0, "y_m": 0, "z_m": 1, "pathloss": {"gamma": 0}}])
    )
    assert "anchors: Tuple should have at least 1 item" in _error(tmp_path, site_dict(anchors=[]))


def test_gateway_mode(tmp_path):
    d = site_dict(mode="gateway")
    for a in d["anchors"]:
        a["role"] = "gateway"
    assert load_site(write(tmp_path, d)).mode == "gateway"
    d["anchors"][0]["role"] = "beacon"
    assert "needs 'gateway' anchors" in _error(tmp_path, d)


def test_file_level_errors(tmp_path):
    p = tmp_path / "site.txt"
    p.write_text("site_id: x")
    with pytest.raises(SiteError, match="unknown site file type"):
        load_site(p)
    with pytest.raises(SiteError, match="missing.yaml: no such site file"):
        load_site(tmp_path / "missing.yaml")
    with pytest.raises(SiteError, match="is a folder"):
        load_site(tmp_path)
    (tmp_path / "latin1.yaml").write_bytes(b"site_id: caf\xe9\n")
    with pytest.raises(SiteError, match="cannot read"):
        load_site(tmp_path / "latin1.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("site_id: [unclosed\n")
    with pytest.raises(SiteError, match=r"bad.yaml:2:1: invalid YAML: expected ',' or '\]'"):
        load_site(bad)
    dup = tmp_path / "dup.yaml"
    dup.write_text("site_id: a\nsite_id: b\n")
    with pytest.raises(SiteError, match="duplicate key 'site_id'"):
        load_site(dup)
    lst = tmp_path / "list.json"
    lst.write_text("[1, 2]")
    with pytest.raises(SiteError, match="mapping at the top level"):
        load_site(lst)
    with pytest.raises(SiteError, match="<text>: invalid JSON"):
        parse_site("{", "json", source="<text>")


# ---------------------------------------------------------------- geometry

WALL = np.array([[0.0, -1.0, 0.0, 1.0]])  # vertical wall on x = 0, y in [-1, 1]


@pytest.mark.parametrize(
    "p, q, crosses",
    [
        ((-1, 0), (1, 0), True),  # proper crossing
        ((-1, 0.9), (1, -0.9), True),
        ((-1, 2), (1, 2), False),  # passes beyond the wall's end
        ((1, -1), (1, 1), False),  # parallel
        ((-1, 1), (1, 1), False),  # touches the wall's end point
        ((-1, 0), (0, 0), False),  # ends on the wall
        ((0, 0), (1, 0), False),  # starts on the wall
        ((0, -2), (0, 2), False),  # collinear, overlapping
        ((0, 2), (0, 3), False),  # collinear, disjoint
        ((-1, 0), (-1, 0), False),  # zero-length path
        ((-1, -0.5), (1, 0.5), True),  # diagonal through the middle
        ((-1, -3), (1, 1), False),  # through the wall's lower end point (0, -1)
    ],
)
def test_walls_crossed_hand_made(p, q, crosses):
    assert geometry.walls_crossed(np.array(p, float), np.array(q, float), WALL) == int(crosses)
    # symmetric in direction
    assert geometry.walls_crossed(np.array(q, float), np.array(p, float), WALL) == int(crosses)


def test_walls_crossed_counts_and_attenuation():
    walls = np.array([[1, -5, 1, 5], [2, -5, 2, 5], [3, -5, 3, 5], [0, 3, 10, 3]], float)
    att = np.array([3.0, 4.0, 5.0, 10.0])
    assert geometry.walls_crossed([0, 0], [2.5, 0], walls) == 2
    assert geometry.attenuation_db([0, 0], [2.5, 0], walls, att) == 7.0
    assert geometry.attenuation_db([0, 0], [4, 4], walls, att) == 22.0
    assert geometry.walls_crossed([0, 0], [0.5, 0], np.zeros((0, 4))) == 0


def test_corner_where_two_walls_meet_counts_neither():
    walls = np.array([[0, 0, 1, 0], [1, 0, 1, 1]], float)
    assert geometry.walls_crossed([0, 1], [2, -1], walls) == 0


def test_broadcasting_particles_by_anchors():
    walls = np.array([[5, -10, 5, 10]], float)
    particles = np.array([[0, 0], [6, 0], [4, 1]], float)  # (N, 2)
    anchors = np.array([[1, 0], [9, 0]], float)  # (K, 2)
    counts = geometry.walls_crossed(particles[:, None, :], anchors[None, :, :], walls)
    assert counts.shape == (3, 2)
    np.testing.assert_array_equal(counts, [[0, 1], [1, 0], [0, 1]])
    assert geometry.segments_cross(particles[:, None, :], anchors[None, :, :], walls).shape == (3, 2, 1)


def test_site_wall_helpers():
    site = Site.model_validate(site_dict())
    assert site.walls_crossed([0, 1], [10, 1]) == 1
    assert site.attenuation_db([0, 1], [10, 1]) == 5.0
    assert site.attenuation_db([0, 4.5], [10, 4.5]) == 0.0  # above the wall's end
    np.testing.assert_array_equal(site.attenuation_db(np.array([[0, 1], [0, 4.5]]), [10, 1]), [5.0, 5.0])


coords = st.floats(-10, 10, allow_nan=False)


@settings(max_examples=400, deadline=None)
@given(st.lists(coords, min_size=8, max_size=8))
def test_crossing_agrees_with_parametric_solution(v):
    """Reference: solve p + t (q - p) = a + u (b - a); cross iff 0 < t, u < 1."""
    p, q, a, b = np.array(v).reshape(4, 2)
    A = np.column_stack([q - p, a - b])
    det = np.linalg.det(A)
    scale = np.abs(q - p).max() * np.abs(b - a).max()
    if abs(det) < 1e-6 * max(scale, 1e-12):
        return  # (near) parallel: the reference is ill-conditioned
    t, u = np.linalg.solve(A, a - p)
    margin = 1e-9
    if min(abs(t), abs(1 - t), abs(u), abs(1 - u)) < margin:
        return  # touching within rounding: either answer is allowed
    want = 0 < t < 1 and 0 < u < 1
    assert bool(geometry.segments_cross(p, q, np.r_[a, b][None, :])[0]) == want


def test_rooms_at_names_the_same_room_as_room_at_for_every_point():
    # the batched lookup the localizer uses against the per-point one: star-shaped polygons, rooms on
    # floors and on none, an axis-aligned room whose edges and corners some points lie on exactly
    from blepos.wire.site import Anchor, Bounds, Floor, Room

    rng = np.random.default_rng(0)
    rooms = []
    for i in range(12):
        n = int(rng.integers(3, 9))
        ang, (cx, cy), rad = np.sort(rng.uniform(0, 2 * np.pi, n)), rng.uniform(2, 18, 2), rng.uniform(1, 6, n)
        rooms.append(Room(name=f"r{i}", points=tuple((float(cx + r * np.cos(a)), float(cy + r * np.sin(a)))
                                                      for a, r in zip(ang, rad)), floor=[None, "g", "u"][i % 3]))
    rooms.append(Room(name="box", points=((0, 0), (10, 0), (10, 10), (0, 10))))
    site = Site(site_id="s", mode="receiver", bounds=Bounds(xmin_m=0, xmax_m=20, ymin_m=0, ymax_m=20),
                anchors=(Anchor(id="a", x_m=1, y_m=1, z_m=1),), rooms=tuple(rooms),
                floors=(Floor(id="g", z_min_m=0, z_max_m=3), Floor(id="u", z_min_m=3, z_max_m=6)))
    x, y = rng.uniform(-1, 21, 3000), rng.uniform(-1, 21, 3000)
    x[:100], y[100:200] = 10.0, 0.0
    x[200:300], y[200:300] = np.round(x[200:300]), np.round(y[200:300])
    floors = [[None, "g", "u"][i % 3] for i in range(len(x))]
    rooms_at = site.rooms_at()
    got = rooms_at(x, y, floors)
    assert got == [site.room_at(a, b, f) for a, b, f in zip(x, y, floors)]
    assert sum(r is not None for r in got) > 1000
    assert rooms_at(x[:50], y[:50]) == [site.room_at(a, b) for a, b in zip(x[:50], y[:50])]
    assert Site(site_id="s", mode="receiver", bounds=site.bounds, anchors=site.anchors).rooms_at()(x[:3], y[:3]) \
        == [None] * 3
