"""Filter specs: a spec string names one filter, a base and options joined by ``+``, e.g.
``PFL+wall-loss+walls+tuned``, and parses into the filter's models (:class:`FilterSpec`).

- bases (:data:`BASES`, each a noise model of :mod:`blepos.engine.measurement`):
  ``PFG``, ``PFG-C``, ``PFL``, ``PFL-C`` (Ghaffari Jadidi et al., ICRA 2018,
  Sec. V; the -C variants are eqs. 3-4 exactly), ``PFL-M``, ``PFL-N`` and
  ``PFL-NC`` (LOS/NLOS mixtures); ``PFL`` scores RSSI in dB with ``+tuned``
  or a wall-loss or radio-map mean, ranges otherwise;
- ``+per-anchor``, ``+wall-loss``, ``+radio-map``: the mean model (default: the
  global log-distance fit);
- ``+relative``, ``+selfcal``: the offset model (default: none): an epoch's
  common offset under a flat prior, or the site's offset, exponent and gains
  learned from the traffic;
- ``+walls``: the motion model's wall constraint;
- ``+tuned``: the parameters `blepos train` learned: white-noise-acceleration
  motion (else the paper's per-step model), the fitted spreads, the outlier
  share of the dB densities, a likelihood temperature, the learned particle
  count and covariance scale (else Table I's: 100 particles, sigma_n = 3 m,
  sigma_ln = 0.4).

Each model says what it accepts: a combination that does not fit raises
ValueError when the spec is made, from the model that refuses it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from blepos.engine.measurement import (ClassifierGate, ClassifierMixture, CloudClassifierMixture, DbGaussian,
                                       EpochOffset, GaussianRange, LearnedOffset, LogDistanceMean, LogNormalRange, LosShareMixture,
                                       Mean, Noise, NoOffset, Offset, RadioMapMean, WallLossMean)
from blepos.engine.motion import ConstantVelocity, Motion, WhiteNoiseAcceleration

__all__ = ["BASES", "DEFAULT_SPEC", "DEFAULT_WALLS_SPEC", "FilterSpec", "OPTIONS", "default_spec", "parse_spec"]


def _pfl(mean: Mean, tuned: bool) -> Noise:
    """PFL ranges in log-normal (the paper's) unless it is tuned or its mean gives no ranges: then in dB."""
    return DbGaussian() if tuned or not mean.invertible else LogNormalRange()


_BASES: dict[str, Callable[[Mean, bool], Noise]] = {
    "PFG": lambda mean, tuned: GaussianRange(),
    "PFG-C": lambda mean, tuned: ClassifierGate(GaussianRange()),
    "PFL": _pfl,
    "PFL-C": lambda mean, tuned: ClassifierGate(LogNormalRange()),
    "PFL-M": lambda mean, tuned: ClassifierMixture(),
    "PFL-N": lambda mean, tuned: LosShareMixture(),
    "PFL-NC": lambda mean, tuned: CloudClassifierMixture(),
}
_MEANS: dict[str, Mean] = {m.token: m for m in (LogDistanceMean(per_anchor=True), WallLossMean(), RadioMapMean())}
_OFFSETS: dict[str, Offset] = {o.token: o for o in (EpochOffset(), LearnedOffset())}

BASES = tuple(_BASES)
OPTIONS = (*_MEANS, "walls", *_OFFSETS, "tuned")
DEFAULT_SPEC = "PFL+per-anchor+selfcal+tuned"
"""The spec used when no model names one, on a site without walls one can walk between: dB-domain
log-normal ranging that starts from the site's path loss and learns the building's reference-power offset,
path-loss exponent and anchor gains from the live traffic (an uncalibrated site's reference power is a
guess), motion noise per second and the outlier share; it needs no calibration and no classifier."""
DEFAULT_WALLS_SPEC = "PFL+per-anchor+walls+selfcal+tuned"
"""The default on a one-floor site whose walls leave its rooms connected (:func:`default_spec`): the same,
with no move through a wall."""


def default_spec(geometry) -> str:
    """The spec used without a model on a site (a :class:`blepos.engine.geometry.Geometry`):
    :data:`DEFAULT_WALLS_SPEC` when the site has one floor and walls between which one can walk
    (:func:`blepos.core.walls.walls_connect`: rooms drawn as closed polygons without doors would trap the
    cloud), else :data:`DEFAULT_SPEC`."""
    from blepos.core.walls import walls_connect

    walls = geometry.wall_array()
    if len(walls) and geometry.n_floors < 2 and walls_connect(walls, geometry.bounds_xy):
        return DEFAULT_WALLS_SPEC
    return DEFAULT_SPEC


@dataclass(frozen=True)
class FilterSpec:
    """One filter: its noise model (which names the base), mean, offset and motion models, and whether it
    runs on the learned parameters. Made by :func:`parse_spec`; each model checks the others on creation."""

    noise: Noise
    mean: Mean
    offset: Offset
    motion: Motion
    tuned: bool = False

    def __post_init__(self) -> None:
        for model in (self.noise, self.mean, self.offset, self.motion):
            model.check(self)

    @property
    def base(self) -> str:
        return self.noise.base

    @property
    def options(self) -> tuple[str, ...]:
        """The spec's options in the order its name writes them."""
        tokens = (self.mean.token, self.motion.token, self.offset.token, "tuned" if self.tuned else "")
        return tuple(t for t in tokens if t)

    @property
    def name(self) -> str:
        return "+".join((self.base, *self.options))

    def __str__(self) -> str:
        return self.name

    @property
    def uses_classifier(self) -> bool:
        return self.noise.uses_classifier

    @property
    def uses_map(self) -> bool:
        """Whether the filter uses the site's walls or a radio map at run time."""
        return self.motion.walls or self.mean.uses_map

    @property
    def plain(self) -> "FilterSpec":
        """The same filter without the classifier (what an epoch without LOS curves is filtered with)."""
        return _compose(self.noise.plain_base, self.options, self.name) if self.uses_classifier else self

    def check_site(self, params, geometry) -> None:
        """Raise ValueError, naming the spec, when the site or the learned parameters lack what a model needs."""
        if self.uses_map and geometry.n_floors > 1:
            raise ValueError(f"{self}: walls and radio maps are per floor plan, and the site has {geometry.n_floors} "
                             "floors; use a spec without +walls, +wall-loss or +radio-map")
        for model in (self.mean, self.noise, self.offset, self.motion):
            model.check_site(self, params, geometry)


def parse_spec(text: str | FilterSpec) -> FilterSpec:
    """'PFL+wall-loss+walls+tuned' -> FilterSpec (case-insensitive). Raises ValueError naming a bad part."""
    if isinstance(text, FilterSpec):
        return text
    base, *opts = str(text).strip().split("+")
    options = tuple(dict.fromkeys(o.strip().lower() for o in opts))  # an option given twice counts once
    for o in options:
        if o not in OPTIONS:
            raise ValueError(f"unknown option {o!r} in {text!r}; options: {', '.join(OPTIONS)}")
    return _compose(base.strip().upper(), options, text)


def _compose(base: str, options: tuple[str, ...], text) -> FilterSpec:
    """The models a base and options name; ``text`` (the spec as given) names the spec in errors."""
    if base not in _BASES:
        raise ValueError(f"unknown base filter {base!r} in {text!r}; bases: {', '.join(BASES)}")
    means = [_MEANS[o] for o in options if o in _MEANS]
    if len(means) > 1:
        other = next((m for m in means if m.token != "per-anchor"), means[0])
        if len(means) == 2 and "per-anchor" in options:
            raise ValueError(f"{text!r}: +{other.token} is a per-anchor fit already: drop +per-anchor")
        raise ValueError(f"{text!r}: give one of {' and '.join(m.token for m in means)}")
    tuned = "tuned" in options
    noise = _BASES[base](means[0] if means else LogDistanceMean(), tuned)
    offsets = [_OFFSETS[o] for o in options if o in _OFFSETS]
    if len(offsets) > 1:
        raise ValueError(f"{text!r}: give one offset model of {' and '.join('+' + o.token for o in offsets)}")
    offset = offsets[0] if offsets else NoOffset()
    motion = (WhiteNoiseAcceleration if tuned else ConstantVelocity)(walls="walls" in options)
    return FilterSpec(noise, means[0] if means else noise.default_mean(), offset, motion, tuned)
