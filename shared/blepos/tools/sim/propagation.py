"""BLE radio propagation and the receiver: from positions to scans.

RSSI of beacon k heard at receiver position x (all in dB, one reading)::

    rssi = a - 10 gamma log10(d / d0)        log-distance path loss, Table I (Sec. IV-B)
           - NLOS loss of the walls crossed   2-D segment intersection (blepos.core.geometry): the sum of
                                              their attenuations ("walls", the harsh default) or a
                                              random extra loss, exponential for one wall
                                              ("exponential", the realistic scenario)
           - people crossing the link         a body per person within its radius of the link
           + S_k(x)                           log-normal shadowing, a Gaussian field in dB
                                              with corr exp(-|dx| / d_corr) (Gudmundson 1991)
           + F                                small-scale fading, Rician (K_LOS) when nothing
                                              blocks the link, Rayleigh-like (K_NLOS) otherwise
           + drift_k(t)                       failing beacon: power falling like a weak battery

then quantised to an integer dBm and kept only above the receiver's
sensitivity (optionally with a reception probability that falls off over a
few dB around ``reception_mid_dbm``). d is the 3-D distance (beacon height vs receiver height), walls
and people act in the floor plane. The LOS label of a reading is geometric:
no wall crossed (what ``blepos train`` derives from a site).

Fading is normalised so that LOS readings have zero mean in dB
(E[10 log10 |h|^2] of the Rician is subtracted), hence a fit of LOS data
recovers Table I's a and gamma; NLOS readings are then weaker by the walls and
by the lower log-mean of Rayleigh fading (about 2 dB with the defaults).
Fading is drawn independently per reading: consecutive readings of one beacon
are 140 ms and 3 cm apart (robot at 0.2 m/s) but come on any of the three
advertising channels, 2 MHz to 80 MHz apart, so their multipath differs.

The receiver (:func:`receiver_scan_times`): the phone reports scans on a
nominal 10 Hz clock; each report is lost with probability 0.3 (so about 7 Hz,
what the paper saw on a nominal 10 Hz), its time stamp jitters by
N(0, 10 ms), and within a report each beacon above sensitivity is heard with
probability 0.95 (advertisements lost to collisions). Pure numerics: no I/O,
no clock, randomness only through ``rng``.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np
from scipy import fft as sfft
from scipy.special import exp1, gammainccinv, ndtr

from blepos.core import geometry
from blepos.core.pathloss import D0_M, PathLoss, log_distance_dbm
from blepos.wire.schemas import RSSI_MAX_DBM, RSSI_MIN_DBM, ScanReading, ScanReport
from blepos.wire.site import Bounds, Site
from blepos.tools.sim.trajectories import random_walks

__all__ = [
    "Failure",
    "LinkSample",
    "NLOS_LOSS_MODELS",
    "RadioModel",
    "ReadingTruth",
    "ShadowField",
    "rician_fading_db",
    "rician_log_mean_db",
    "nlos_loss_db",
    "receiver_scan_times",
    "shadowing_field",
    "simulate_links",
    "simulate_scans",
]

_DB_PER_NEPER_POWER = 10.0 / np.log(10.0)
NLOS_LOSS_MODELS = ("walls", "exponential")


# --------------------------------------------------------------------------- model


@dataclass(frozen=True)
class Failure:
    """A failing beacon.

    kind "drift": from ``start_s`` its power falls by ``drift_db_per_s`` per
    second (a weak battery), by at most ``max_drop_db``; kind "dead": never
    heard from ``start_s`` on (0: dead all along).
    """

    beacon_id: str
    kind: Literal["drift", "dead"]
    start_s: float = 0.0
    drift_db_per_s: float = 0.05
    max_drop_db: float = 40.0

    def __post_init__(self) -> None:
        if self.kind not in ("drift", "dead"):
            raise ValueError(f"Failure.kind must be 'drift' or 'dead', got {self.kind!r}")
        if self.drift_db_per_s < 0 or self.max_drop_db < 0:
            raise ValueError("drift_db_per_s and max_drop_db must be >= 0")

    def offset_db(self, t_s) -> np.ndarray:
        """Power change at times t_s (...), dB (<= 0)."""
        t = np.asarray(t_s, dtype=float)
        if self.kind != "drift":
            return np.zeros_like(t)
        return -np.clip(self.drift_db_per_s * (t - self.start_s), 0.0, self.max_drop_db)

    def dead(self, t_s) -> np.ndarray:
        """Whether the beacon is silent at times t_s (...)."""
        t = np.asarray(t_s, dtype=float)
        return (t >= self.start_s) if self.kind == "dead" else np.zeros(t.shape, dtype=bool)


@dataclass(frozen=True)
class RadioModel:
    """Every propagation and receiver parameter of the simulator; defaults documented in docs/simulator.md.

    Path loss from Table I of the paper. Not in the paper, chosen as typical
    indoor 2.4 GHz values: shadowing 3 dB with 3 m decorrelation (Gudmundson's
    exponential correlation; indoor decorrelation distances are metres),
    Rician K = 4 (6 dB) in LOS and Rayleigh (K = 0) when a wall or a person
    blocks the direct path; together LOS readings spread about 4.4 dB
    (:meth:`pathloss_model`; the blepos default ``sigma_db`` is 4.0 dB). Four people walk at 1 m/s, each a 0.25 m
    radius body costing 6 dB to a link through it (body shadowing at 2.4 GHz
    is reported from a few dB to over 10 dB).

    NLOS loss (``nlos_loss``): "walls" (the default, the harsh scenario) takes
    off the sum of the attenuations of the walls crossed. "exponential" (the
    realistic scenario, :data:`blepos.tools.sim.scenario.REALISTIC_RADIO`) draws an
    extra loss instead: each wall crossed costs an exponentially distributed
    loss with mean ``nlos_mean_db_by_kind[kind]`` (the wall's
    ``attenuation_db`` for a kind not listed); a link's total is the
    moment-matched Gamma of that sum (exact for equal means: Gamma(n walls)).
    The draw is spatially correlated: a Gaussian copula field per beacon with
    decorrelation ``nlos_decorr_m``, drawn with the day like the shadowing.
    Reception: with ``reception_width_db`` > 0 a reading is heard with
    probability p_receive Phi((rssi - reception_mid_dbm) / reception_width_db)
    (a packet error rate rising near sensitivity); 0 keeps the hard cut at
    ``sensitivity_dbm`` alone.
    """

    a_dbm: float = -64.53  # Table I (A_X): RSSI at d0_m
    gamma: float = 1.72  # Table I: path-loss exponent
    d0_m: float = D0_M  # Table I: reference distance
    shadow_sigma_db: float = 3.0  # log-normal shadowing spread
    shadow_decorr_m: float = 3.0  # Gudmundson: corr = exp(-d / d_corr)
    shadow_step_m: float = 0.25  # grid of the sampled shadowing field
    fading: bool = True
    k_los: float = 4.0  # Rician K (linear, 6 dB) with a clear direct path
    k_nlos: float = 0.0  # Rayleigh through walls or bodies
    n_people: int = 4
    person_radius_m: float = 0.25
    person_attenuation_db: float = 6.0
    person_speed_mps: float = 1.0
    failures: tuple[Failure, ...] = ()
    nominal_rate_hz: float = 10.0  # the phone's nominal scan rate
    scan_drop_prob: float = 0.3  # lost scan reports: 10 Hz nominal -> 7 Hz (Sec. IV)
    jitter_sd_s: float = 0.01  # time-stamp jitter, clipped to +-0.4 period
    p_receive: float = 0.95  # per beacon and scan: advertisement received
    sensitivity_dbm: float = -100.0  # weaker readings are not reported
    min_distance_m: float = 0.1  # path loss is evaluated at >= this distance
    nlos_loss: str = "walls"  # "walls": sum of wall attenuations; "exponential": random extra loss per wall
    nlos_mean_db_by_kind: tuple[tuple[str, float], ...] = ()  # exponential: mean loss of one wall by kind
    nlos_decorr_m: float = 3.0  # exponential: decorrelation distance of the extra-loss draw
    reception_mid_dbm: float = -94.0  # soft reception: 50 % heard here (with reception_width_db > 0)
    reception_width_db: float = 0.0  # 0: hard cut at sensitivity_dbm only

    def __post_init__(self) -> None:
        if self.d0_m <= 0 or self.min_distance_m <= 0:
            raise ValueError("d0_m and min_distance_m must be > 0")
        if self.shadow_sigma_db < 0 or self.shadow_decorr_m <= 0 or self.shadow_step_m <= 0:
            raise ValueError("need shadow_sigma_db >= 0, shadow_decorr_m > 0, shadow_step_m > 0")
        if self.k_los < 0 or self.k_nlos < 0:
            raise ValueError("Rician K factors must be >= 0")
        if self.n_people < 0 or self.person_radius_m < 0 or self.person_attenuation_db < 0:
            raise ValueError("people parameters must be >= 0")
        if not (0.0 <= self.scan_drop_prob < 1.0 and 0.0 < self.p_receive <= 1.0 and self.nominal_rate_hz > 0):
            raise ValueError("need 0 <= scan_drop_prob < 1, 0 < p_receive <= 1, nominal_rate_hz > 0")
        if self.nlos_loss not in NLOS_LOSS_MODELS:
            raise ValueError(f"nlos_loss must be one of {NLOS_LOSS_MODELS}, got {self.nlos_loss!r}")
        kinds = self.nlos_mean_db_by_kind
        kinds = tuple(sorted((str(k), float(v)) for k, v in (kinds.items() if isinstance(kinds, dict) else kinds)))
        if any(v <= 0 for _, v in kinds) or self.nlos_decorr_m <= 0 or self.reception_width_db < 0:
            raise ValueError("need nlos_mean_db_by_kind > 0, nlos_decorr_m > 0, reception_width_db >= 0")
        object.__setattr__(self, "nlos_mean_db_by_kind", kinds)
        object.__setattr__(self, "failures", tuple(self.failures))

    @property
    def effective_rate_hz(self) -> float:
        """Expected scan reports per second: nominal rate x (1 - drop probability)."""
        return self.nominal_rate_hz * (1.0 - self.scan_drop_prob)

    def fading_sd_db(self, k: float | None = None) -> float:
        """Standard deviation of the fading term in dB (Rician K, default ``k_los``); 0 without fading."""
        if not self.fading:
            return 0.0
        return float(np.sqrt(_rician_db_var(self.k_los if k is None else k)))

    def pathloss_model(self) -> PathLoss:
        """The LOS path-loss curve with the total LOS spread (shadowing and fading) as sigma_db."""
        sigma = float(np.hypot(self.shadow_sigma_db, self.fading_sd_db()))
        return PathLoss(self.a_dbm, self.gamma, max(sigma, 1e-6), self.d0_m)

    def mean_rssi_dbm(self, distance_m) -> np.ndarray:
        """Path-loss mean (no walls, people, shadowing or fading), dBm: any shape."""
        d = np.maximum(np.asarray(distance_m, dtype=float), self.min_distance_m)
        return log_distance_dbm(self.a_dbm, self.gamma, self.d0_m, d)

    def with_(self, **changes: Any) -> RadioModel:
        """A copy with some parameters changed."""
        return replace(self, **changes)

    def wall_means_db(self, site: Site) -> np.ndarray:
        """Mean NLOS loss of each wall of ``site`` (W,), dB: its attenuation ("walls"), or under "exponential"
        the mean of its kind in ``nlos_mean_db_by_kind`` (its attenuation for a kind not listed)."""
        att = site.wall_attenuations_db()
        if self.nlos_loss != "exponential":
            return att
        by_kind = dict(self.nlos_mean_db_by_kind)
        return np.array([by_kind.get(str(w.kind), a) for w, a in zip(site.walls, att)], dtype=float)

    def reception_prob(self, rssi_true_dbm) -> np.ndarray | float:
        """Probability that an advertisement at this (unquantised) RSSI is heard, before the sensitivity cut."""
        if self.reception_width_db == 0.0:
            return self.p_receive
        return self.p_receive * ndtr((np.asarray(rssi_true_dbm, float) - self.reception_mid_dbm)
                                     / self.reception_width_db)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (failures as a list of dicts)."""
        d = asdict(self)
        d["failures"] = [asdict(f) for f in self.failures]
        d["nlos_mean_db_by_kind"] = dict(self.nlos_mean_db_by_kind)
        return d

    def simulate_scans(self, site: Site, traj_t_s, traj_xy, rng: np.random.Generator, target_id: str = "phone", **kw):
        """Same as :func:`simulate_scans` with this model."""
        return simulate_scans(site, traj_t_s, traj_xy, self, rng, target_id=target_id, **kw)


# --------------------------------------------------------------------------- fading


def rician_log_mean_db(k: float) -> float:
    """E[10 log10 |h|^2] for Rician fading with K factor ``k`` (linear) and E|h|^2 = 1, dB.

    With |h|^2 (K + 1) ~ noncentral chi-square (2 dof, noncentrality 2K, halved):
    E[ln |h|^2] = ln K + E1(K) - ln(K + 1) for K > 0 and -gamma_Euler (Rayleigh)
    at K = 0 (the limit, since E1(K) = -gamma_Euler - ln K + O(K)).
    """
    if k < 0:
        raise ValueError(f"K must be >= 0, got {k}")
    if k == 0.0:
        return float(-np.euler_gamma * _DB_PER_NEPER_POWER)
    return float((np.log(k) + exp1(k) - np.log1p(k)) * _DB_PER_NEPER_POWER)


@functools.lru_cache(maxsize=32)
def _rician_db_var(k: float, n: int = 200_001) -> float:
    """Var[10 log10 |h|^2] of Rician fading, by quadrature over the Rice power pdf (deterministic)."""
    # power x = |h|^2 with E x = 1: pdf (K+1) exp(-K - (K+1) x) I0(2 sqrt(K (K+1) x))
    from scipy.special import i0e

    u = np.linspace(-12.0, 4.0, n)  # x = 10**u spans every relevant fade
    x = 10.0**u
    arg = 2.0 * np.sqrt(k * (k + 1.0) * x)
    pdf = (k + 1.0) * np.exp(-k - (k + 1.0) * x + arg) * i0e(arg)
    w = pdf * x * np.log(10.0)  # dx = x ln10 du
    du = u[1] - u[0]
    z = 10.0 * u
    m = np.sum(w * z) * du
    return float(np.sum(w * (z - m) ** 2) * du / (np.sum(w) * du))


def rician_fading_db(rng: np.random.Generator, k, shape=None) -> np.ndarray:
    """Fading power gains in dB, 10 log10 |h|^2 with h ~ Rician(K = k), E|h|^2 = 1.

    h = sqrt(K / (K + 1)) + sqrt(1 / (K + 1)) CN(0, 1); k: scalar or array
    (broadcast to ``shape``, default k's shape).
    """
    k = np.asarray(k, dtype=float)
    shape = k.shape if shape is None else shape
    k = np.broadcast_to(k, shape)
    s = np.sqrt(0.5 / (k + 1.0))
    re = np.sqrt(k / (k + 1.0)) + s * rng.standard_normal(shape)
    im = s * rng.standard_normal(shape)
    return 10.0 * np.log10(np.maximum(re * re + im * im, 1e-12))


# --------------------------------------------------------------------------- shadowing


@dataclass(frozen=True)
class ShadowField:
    """Shadowing fields in dB on a regular grid, one per beacon, read by bilinear interpolation.

    values_db: (K, nx, ny) at x0_m + i step_m, y0_m + j step_m.
    """

    x0_m: float
    y0_m: float
    step_m: float
    values_db: np.ndarray

    def at(self, xy) -> np.ndarray:
        """Field values at points xy (M, 2) for every beacon: (M, K), dB. Points outside are clamped to the grid."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        K, nx, ny = self.values_db.shape
        fx = np.clip((xy[:, 0] - self.x0_m) / self.step_m, 0.0, nx - 1.000001)
        fy = np.clip((xy[:, 1] - self.y0_m) / self.step_m, 0.0, ny - 1.000001)
        i, j = fx.astype(int), fy.astype(int)
        wx, wy = fx - i, fy - j
        V = self.values_db
        out = (
            V[:, i, j] * (1 - wx) * (1 - wy)
            + V[:, i + 1, j] * wx * (1 - wy)
            + V[:, i, j + 1] * (1 - wx) * wy
            + V[:, i + 1, j + 1] * wx * wy
        )
        return out.T


def shadowing_field(
    rng: np.random.Generator,
    bounds: Bounds,
    n_fields: int,
    sigma_db: float,
    decorr_m: float,
    step_m: float = 0.25,
    *,
    margin_m: float = 1.0,
    common_frac: float = 0.0,
) -> ShadowField:
    """Gaussian random fields, one per beacon, with covariance sigma^2 exp(-|dx| / decorr_m) (Gudmundson).

    Sampled by circulant embedding: white noise on a periodic grid covering
    ``bounds`` grown by ``margin_m``, plus 4 decorr_m of padding so the wrap
    adds correlation below exp(-4), filtered in the Fourier domain by the
    square root of the covariance's spectrum (negative eigenvalues clipped).
    common_frac: share rho of the variance common to all fields (co-located
    beacons see the same obstacles): field_k = sqrt(rho) g_0 + sqrt(1 - rho) g_k.
    """
    if not 0.0 <= common_frac <= 1.0:
        raise ValueError(f"common_frac must be in [0, 1], got {common_frac}")
    x0, y0 = bounds.xmin_m - margin_m, bounds.ymin_m - margin_m
    nx = int(np.ceil((bounds.xmax_m - bounds.xmin_m + 2 * margin_m) / step_m)) + 2
    ny = int(np.ceil((bounds.ymax_m - bounds.ymin_m + 2 * margin_m) / step_m)) + 2
    if sigma_db == 0.0 or n_fields == 0:
        return ShadowField(x0, y0, step_m, np.zeros((n_fields, nx, ny)))
    pad = int(np.ceil(4.0 * decorr_m / step_m))
    px, py = sfft.next_fast_len(nx + pad, real=True), sfft.next_fast_len(ny + pad, real=True)
    ix = np.minimum(np.arange(px), px - np.arange(px)) * step_m
    iy = np.minimum(np.arange(py), py - np.arange(py)) * step_m
    C = np.exp(-np.hypot(ix[:, None], iy[None, :]) / decorr_m)  # first row of the circulant covariance
    lam = np.maximum(sfft.rfft2(C).real, 0.0)
    n_draw = n_fields + (1 if common_frac > 0 else 0)
    white = rng.standard_normal((n_draw, px, py))
    G = sfft.irfft2(np.sqrt(lam) * sfft.rfft2(white, axes=(-2, -1)), s=(px, py), axes=(-2, -1))[:, :nx, :ny]
    if common_frac > 0:
        G = np.sqrt(common_frac) * G[:1] + np.sqrt(1.0 - common_frac) * G[1:]
    return ShadowField(x0, y0, step_m, sigma_db * G)


def nlos_loss_db(mean_db, sum_sq_db, g) -> np.ndarray:
    """Extra loss of NLOS links, dB: a Gamma variable with the given mean and variance, drawn by copula.

    mean_db: (...) sum of the means of the walls crossed (0: no wall, no loss);
    sum_sq_db: (...) sum of their squares (the variance of a sum of independent
    exponentials); g: (...) standard normal values (a field read at the
    receiver). Shape = mean^2 / var, scale = var / mean: an exponential for one
    wall, Gamma(n) for n walls of equal mean. The upper tail is read as
    Q(shape, .)^-1 of Phi(-g), so large g gives large losses without rounding.
    """
    mean_db = np.asarray(mean_db, float)
    sum_sq_db = np.asarray(sum_sq_db, float)
    out = np.zeros(np.broadcast_shapes(mean_db.shape, np.shape(g)))
    on = mean_db > 0
    if on.any():
        m, v = mean_db[on], sum_sq_db[on]
        shape, scale = m * m / v, v / m
        out[on] = scale * gammainccinv(shape, ndtr(-np.broadcast_to(g, out.shape)[on]))
    return out


# --------------------------------------------------------------------------- receiver


def receiver_scan_times(t0_s: float, t1_s: float, radio: RadioModel, rng: np.random.Generator) -> np.ndarray:
    """Time stamps of the scan reports in [t0_s, t1_s]: (n,), increasing.

    Slots every 1 / nominal_rate_hz from t0_s; each kept with probability
    1 - scan_drop_prob; jitter N(0, jitter_sd_s^2) clipped to +-0.4 period.
    """
    period = 1.0 / radio.nominal_rate_hz
    n = int(np.floor((t1_s - t0_s) / period + 1e-9)) + 1
    slots = t0_s + period * np.arange(n)
    keep = rng.random(n) >= radio.scan_drop_prob
    jitter = np.clip(radio.jitter_sd_s * rng.standard_normal(n), -0.4 * period, 0.4 * period)
    t = slots + jitter
    return t[keep & (t >= t0_s) & (t <= t1_s)]


# --------------------------------------------------------------------------- links


@dataclass(frozen=True)
class LinkSample:
    """Every beacon-receiver link at every epoch (dense), before and after the receiver.

    t_s (M,), xy_m (M, 2), anchor_ids (K,); the rest (M, K):
    distance_m (3-D), walls_crossed, los (no wall crossed), people_blocking
    (bodies on the link), wall_db (the NLOS loss of the walls crossed, either model), people_db,
    shadow_db, fading_db, failure_db
    (the terms of the module docstring's sum), rssi_true_dbm (the sum, not
    quantised), heard (reported), rssi_dbm (integer dBm where heard, NaN elsewhere).
    """

    t_s: np.ndarray
    xy_m: np.ndarray
    anchor_ids: tuple[str, ...]
    distance_m: np.ndarray
    walls_crossed: np.ndarray
    los: np.ndarray
    people_blocking: np.ndarray
    wall_db: np.ndarray
    people_db: np.ndarray
    shadow_db: np.ndarray
    fading_db: np.ndarray
    failure_db: np.ndarray
    rssi_true_dbm: np.ndarray
    heard: np.ndarray
    rssi_dbm: np.ndarray


def _people_blocking(rx: np.ndarray, bx: np.ndarray, people: np.ndarray, radius: float) -> np.ndarray:
    """Bodies within ``radius`` of each link: rx (M, 2), bx (K, 2), people (M, P, 2) -> int (M, K)."""
    if people.shape[1] == 0 or radius == 0.0:
        return np.zeros((len(rx), len(bx)), dtype=int)
    a = rx[:, None, None, :]  # (M, 1, 1, 2)
    ab = bx[None, :, None, :] - a  # (M, K, 1, 2)
    ap = people[:, None, :, :] - a  # (M, 1, P, 2)
    L2 = np.maximum((ab * ab).sum(-1), 1e-300)
    t = np.clip((ap * ab).sum(-1) / L2, 0.0, 1.0)  # (M, K, P)
    d = np.linalg.norm(ap - t[..., None] * ab, axis=-1)
    return (d < radius).sum(-1)


def _people_at(site: Site, t_s: np.ndarray, radio: RadioModel, rng: np.random.Generator) -> np.ndarray:
    """People positions at times t_s (M,): (M, P, 2), walking random walks over [min t, max t]."""
    if radio.n_people == 0 or len(t_s) == 0:
        return np.zeros((len(t_s), 0, 2))
    t0 = float(np.min(t_s))
    tw, P = random_walks(site, rng, radio.n_people, float(np.max(t_s)) - t0, speed_mps=radio.person_speed_mps)
    rel = np.asarray(t_s, dtype=float) - t0
    out = np.empty((len(t_s), radio.n_people, 2))
    for p in range(radio.n_people):
        out[:, p, 0] = np.interp(rel, tw, P[p, :, 0])
        out[:, p, 1] = np.interp(rel, tw, P[p, :, 1])
    return out


def simulate_links(
    site: Site,
    t_s,
    xy,
    radio: RadioModel,
    rng: np.random.Generator,
    *,
    shadow: ShadowField | None = None,
    nlos_field: ShadowField | None = None,
    people_xy=None,
    chunk: int = 512,
) -> LinkSample:
    """Every beacon's reading at every receiver epoch: :class:`LinkSample`.

    t_s: (M,) s; xy: (M, 2) receiver positions, m (at the site's receiver height).
    shadow: the shadowing of the day (one field per site anchor); None draws a
      new one over the site's bounds. nlos_field: with ``radio.nlos_loss ==
      "exponential"``, the day's unit Gaussian field per anchor whose copula
      draws the extra loss (:func:`nlos_loss_db`); None draws one (only if the
      site has walls). people_xy: (M, P, 2) people positions;
      None walks ``radio.n_people`` random walkers over the time span.
    chunk: epochs per block of the wall-crossing computation (memory bound).
    Random draws, in order: shadowing (if drawn), the NLOS field (if drawn),
    people (if walked), fading, reception. The "walls" model draws no NLOS
    field, so its draws are those of the simulator before the option existed.
    """
    t_s = np.asarray(t_s, dtype=float).reshape(-1)
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    if len(t_s) != len(xy):
        raise ValueError(f"t_s has {len(t_s)} epochs but xy has {len(xy)}")
    ids = site.anchor_ids()
    A = site.anchor_positions()
    K, M = len(ids), len(t_s)
    index = site.anchor_index()
    for f in radio.failures:
        if f.beacon_id not in index:
            raise ValueError(f"failure names beacon {f.beacon_id!r}, not in site {site.site_id!r}")

    if shadow is None:
        shadow = shadowing_field(
            rng, site.bounds, K, radio.shadow_sigma_db, radio.shadow_decorr_m, radio.shadow_step_m
        )
    elif shadow.values_db.shape[0] != K:
        raise ValueError(f"shadow has {shadow.values_db.shape[0]} fields for {K} anchors")
    exponential = radio.nlos_loss == "exponential" and len(site.walls) > 0
    if exponential and nlos_field is None:
        nlos_field = shadowing_field(rng, site.bounds, K, 1.0, radio.nlos_decorr_m, radio.shadow_step_m)
    elif exponential and nlos_field.values_db.shape[0] != K:
        raise ValueError(f"nlos_field has {nlos_field.values_db.shape[0]} fields for {K} anchors")
    people = _people_at(site, t_s, radio, rng) if people_xy is None else np.asarray(people_xy, dtype=float)

    distance = geometry.anchor_distances(xy[:, :1], xy[:, 1:], site.receiver_height_m, A)
    walls = site.walls_array()
    att = radio.wall_means_db(site)
    crossed = np.zeros((M, K), dtype=int)
    wall_db = np.zeros((M, K))
    wall_db2 = np.zeros((M, K)) if exponential else None
    if len(walls):
        for s in range(0, M, chunk):
            X = geometry.segments_cross(xy[s : s + chunk, None, :], A[None, :, :2], walls)  # (m, K, W)
            crossed[s : s + chunk] = X.sum(-1)
            wall_db[s : s + chunk] = X.astype(float) @ att
            if exponential:
                wall_db2[s : s + chunk] = X.astype(float) @ (att * att)
    if exponential:
        wall_db = nlos_loss_db(wall_db, wall_db2, nlos_field.at(xy))
    blocking = _people_blocking(xy, A[:, :2], people, radio.person_radius_m)
    people_db = radio.person_attenuation_db * blocking
    los = crossed == 0
    shadow_db = shadow.at(xy)
    if radio.fading:
        k = np.where(los & (blocking == 0), radio.k_los, radio.k_nlos)
        fading_db = rician_fading_db(rng, k) - rician_log_mean_db(radio.k_los)
    else:
        fading_db = np.zeros((M, K))
    failure_db = np.zeros((M, K))
    dead = np.zeros((M, K), dtype=bool)
    for f in radio.failures:
        j = index[f.beacon_id]
        failure_db[:, j] += f.offset_db(t_s)
        dead[:, j] |= f.dead(t_s)

    rssi_true = radio.mean_rssi_dbm(distance) - wall_db - people_db + shadow_db + fading_db + failure_db
    q = np.clip(np.round(rssi_true), RSSI_MIN_DBM, RSSI_MAX_DBM)
    heard = (q >= radio.sensitivity_dbm) & ~dead & (rng.random((M, K)) < radio.reception_prob(rssi_true))
    return LinkSample(
        t_s=t_s, xy_m=xy, anchor_ids=ids, distance_m=distance, walls_crossed=crossed, los=los,
        people_blocking=blocking, wall_db=wall_db, people_db=people_db, shadow_db=shadow_db,
        fading_db=fading_db, failure_db=failure_db, rssi_true_dbm=rssi_true, heard=heard,
        rssi_dbm=np.where(heard, q, np.nan),
    )


# --------------------------------------------------------------------------- scans


@dataclass(frozen=True)
class ReadingTruth:
    """Ground truth of every reading in the scans, in scan order (all (n,)).

    seq, t_s: the scan's; anchor_id; rssi_dbm (as reported); distance_m (3-D);
    los (no wall crossed); walls_crossed; people_blocking; x_m, y_m (receiver).
    links: the dense :class:`LinkSample` at the scan epochs (unheard links too).
    """

    seq: np.ndarray
    t_s: np.ndarray
    anchor_id: np.ndarray
    rssi_dbm: np.ndarray
    distance_m: np.ndarray
    los: np.ndarray
    walls_crossed: np.ndarray
    people_blocking: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    links: LinkSample = field(repr=False)

    def __len__(self) -> int:
        return int(self.rssi_dbm.shape[0])

    def los_share(self) -> float:
        """Fraction of readings labelled LOS."""
        return float(np.mean(self.los)) if len(self) else float("nan")


def simulate_scans(
    site: Site,
    traj_t_s,
    traj_xy,
    radio: RadioModel,
    rng: np.random.Generator,
    target_id: str = "phone",
    *,
    shadow: ShadowField | None = None,
    nlos_field: ShadowField | None = None,
) -> tuple[list[ScanReport], ReadingTruth]:
    """Scans a phone moving along a trajectory would report, with per-reading truth.

    traj_t_s: (T,) s, increasing; traj_xy: (T, 2) m. Scan times come from
    :func:`receiver_scan_times` over [traj_t_s[0], traj_t_s[-1]], the phone's
    position at each by linear interpolation. Returns receiver-mode
    ScanReports (source_id = target_id, seq 0, 1, ... over the non-empty
    scans; a scan in which no beacon was heard is not reported) and a
    :class:`ReadingTruth`. shadow: the day's shadowing, as in
    :func:`simulate_links` (pass the same field to several runs for the same
    day; ``nlos_field`` likewise for the realistic NLOS loss). Random draws, in
    order: scan times, then those of :func:`simulate_links`.
    """
    traj_t_s = np.asarray(traj_t_s, dtype=float).reshape(-1)
    traj_xy = np.asarray(traj_xy, dtype=float).reshape(-1, 2)
    if len(traj_t_s) != len(traj_xy) or len(traj_t_s) < 2 or np.any(np.diff(traj_t_s) <= 0):
        raise ValueError("traj_t_s must be increasing, with one (x, y) per time and at least two")
    t = receiver_scan_times(float(traj_t_s[0]), float(traj_t_s[-1]), radio, rng)
    xy = np.column_stack([np.interp(t, traj_t_s, traj_xy[:, 0]), np.interp(t, traj_t_s, traj_xy[:, 1])])
    links = simulate_links(site, t, xy, radio, rng, shadow=shadow, nlos_field=nlos_field)
    ids = np.asarray(links.anchor_ids, dtype=object)
    scans: list[ScanReport] = []
    m_idx, k_idx = np.nonzero(links.heard)  # row-major: scan order, then anchor order
    rows = np.flatnonzero(links.heard.any(axis=1))
    seq_of_row = -np.ones(len(t), dtype=int)
    seq_of_row[rows] = np.arange(len(rows))
    starts = np.searchsorted(m_idx, rows)
    ends = np.searchsorted(m_idx, rows, side="right")
    rssi = links.rssi_dbm
    for s, m, a, b in zip(range(len(rows)), rows, starts, ends):
        readings = tuple(ScanReading(id=ids[k], rssi_dbm=float(rssi[m, k])) for k in k_idx[a:b])
        scans.append(
            ScanReport(source_id=target_id, kind="receiver", t_s=float(t[m]), seq=s, readings=readings,
                       site_id=site.site_id)
        )
    truth = ReadingTruth(
        seq=seq_of_row[m_idx], t_s=t[m_idx], anchor_id=ids[k_idx].astype(str), rssi_dbm=rssi[m_idx, k_idx],
        distance_m=links.distance_m[m_idx, k_idx], los=links.los[m_idx, k_idx],
        walls_crossed=links.walls_crossed[m_idx, k_idx], people_blocking=links.people_blocking[m_idx, k_idx],
        x_m=xy[m_idx, 0], y_m=xy[m_idx, 1], links=links,
    )
    return scans, truth
