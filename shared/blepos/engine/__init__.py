"""The filter engine: one spec string selects the same filter in the localizer, `blepos eval`, `blepos demo`,
`blepos train`'s cross-validation and the experiments.

- :mod:`~blepos.engine.spec`: a spec string (``PFL+wall-loss+walls+tuned``)
  parses into a :class:`FilterSpec` of four models, each refusing what it
  cannot take;
- :mod:`~blepos.engine.measurement`: the mean, noise and offset models and
  the epochs' log-likelihood;
- :mod:`~blepos.engine.motion`: the motion models, first clouds and floors;
- :mod:`~blepos.engine.params`: what `blepos train` learned (:class:`EngineParams`),
  or the site file's path loss;
- :mod:`~blepos.engine.geometry`: what the engine needs of a site (:class:`Geometry`);
- :mod:`~blepos.engine.engine`: :class:`Engine`, a spec bound to parameters
  and a site: the parts of one SIR step for :class:`blepos.engine.tracker.Tracker`;
- :mod:`~blepos.engine.fit`, :mod:`~blepos.engine.learn`: the fits and the
  spec's choice by cross-validation; :mod:`~blepos.engine.model`: model files.
"""

from blepos.engine.engine import TWO_SIGMA_COVERAGE, Engine
from blepos.engine.geometry import Geometry
from blepos.engine.motion import BOUNDS_SIGMA_M, FLOOR_DWELL_S
from blepos.engine.params import DEFAULT_OUTLIER_SHARE, DEFAULT_PARTICLES, DEFAULT_TEMPERATURE, WALKING_Q_M2PS3, EngineParams
from blepos.engine.spec import BASES, DEFAULT_SPEC, DEFAULT_WALLS_SPEC, OPTIONS, FilterSpec, default_spec, parse_spec

__all__ = ["BASES", "BOUNDS_SIGMA_M", "DEFAULT_OUTLIER_SHARE", "DEFAULT_PARTICLES", "DEFAULT_SPEC",
           "DEFAULT_TEMPERATURE", "DEFAULT_WALLS_SPEC", "Engine", "EngineParams", "FLOOR_DWELL_S", "FilterSpec",
           "Geometry", "OPTIONS", "TWO_SIGMA_COVERAGE", "WALKING_Q_M2PS3", "default_spec", "parse_spec"]
