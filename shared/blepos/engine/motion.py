"""Motion models: how the particles move between two epochs, where the first cloud is drawn and what
keeps a particle on the site.

- :class:`ConstantVelocity`: the paper's constant-velocity model with Table I's
  process noise once per step (:func:`blepos.core.pf.predict`), and a soft
  floor constraint in the likelihood (the untuned specs);
- :class:`WhiteNoiseAcceleration`: noise that grows with the real time step
  (density q, learned), particles that cross a bound reflected back (``+tuned``);
- ``walls`` on either (``+walls``): a predicted move through a wall is undone
  (:class:`blepos.core.walls.WallConstraint`) and the first cloud is drawn
  inside the site's outline;
- :class:`FloorChanges`: on a site with two or more floors, after the plane's
  move a particle changes floor now and then (its height is the fifth state
  column).

:class:`MotionModel` binds a spec's motion to an engine's site and parameters.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from blepos.core import pf
from blepos.core.walls import WallConstraint, inside_outline
from blepos.engine.kernels import wna_move

if TYPE_CHECKING:
    from blepos.engine.geometry import Geometry
    from blepos.engine.params import EngineParams
    from blepos.engine.spec import FilterSpec

__all__ = ["BOUNDS_SIGMA_M", "ConstantVelocity", "FLOOR_DWELL_S", "FloorChanges", "Motion", "MotionModel",
           "WhiteNoiseAcceleration"]

FLOOR_DWELL_S = 60.0
"""Mean time a particle stays on its floor before the prediction moves it to another (sites with floors)."""
BOUNDS_SIGMA_M = 0.5  # soft floor constraint of the untuned filters, m


class Motion:
    """Base of the motion models; ``walls``: the +walls constraint on the moves and the first cloud.

    soft_bounds: the likelihood keeps particles near the bounds (the motion
    itself does not).
    """

    walls: bool = False
    soft_bounds: ClassVar[bool] = False

    @property
    def token(self) -> str:
        return "walls" if self.walls else ""

    def check(self, spec: FilterSpec) -> None:
        """Raise ValueError, naming the spec, when the spec does not fit this motion."""

    def check_site(self, spec: FilterSpec, params: EngineParams, geometry: Geometry) -> None:
        if self.walls and len(geometry.wall_array()) == 0:
            raise ValueError(f"{spec}: the site has no walls")

    def plane_predict(self, params: EngineParams, bounds_xy) -> pf.PredictFn | None:
        """The move in the plane, (X, dt_s, rng) -> X; None: :func:`blepos.core.pf.predict` with the step's
        configuration."""
        raise NotImplementedError


@dataclass(frozen=True)
class ConstantVelocity(Motion):
    """The paper's model (Sec. V): x' = F(dt) x + u, u ~ N(0, Q) with Table I's Q once per prediction."""

    walls: bool = False
    soft_bounds: ClassVar[bool] = True

    def check(self, spec: FilterSpec) -> None:
        if spec.tuned:
            raise ValueError(f"{spec}: +tuned moves the particles with white-noise acceleration")

    def plane_predict(self, params: EngineParams, bounds_xy) -> None:
        return None


@dataclass(frozen=True)
class WhiteNoiseAcceleration(Motion):
    """Constant velocity with white-noise acceleration of density q (Bar-Shalom et al. 2001, Sec. 6.2.2):
    Q(dt) per axis = q [[dt^3/3, dt^2/2], [dt^2/2, dt]], dt per target; a particle that crosses a bound is
    reflected back (its velocity across it stopped), and one that would land beyond the far side is redrawn
    uniformly across the site (:func:`blepos.engine.kernels.wna_move`): no particle and no pose leaves the site, and after a
    gap the cloud spreads over it instead of piling up on its edges."""

    walls: bool = False

    def check(self, spec: FilterSpec) -> None:
        if not spec.tuned:
            raise ValueError(f"{spec}: white-noise acceleration moves with the learned q, which comes with +tuned")

    def plane_predict(self, params: EngineParams, bounds_xy) -> pf.PredictFn:
        q = params.motion_q
        bounds = np.array(bounds_xy, float)

        def predict(X: np.ndarray, dt_s, rng: np.random.Generator) -> np.ndarray:
            T = X.shape[0]
            dt = np.broadcast_to(np.asarray(dt_s, float), (T,))[:, None]
            c11, c12, c22 = q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt
            l11 = np.sqrt(c11)
            l21 = np.divide(c12, l11, out=np.zeros_like(c12), where=l11 > 0)
            l22 = np.sqrt(np.maximum(c22 - l21**2, 0.0))
            e = rng.standard_normal(X.shape[:-1] + (4,))
            X = np.ascontiguousarray(X, float)
            out = np.empty_like(X)
            far = wna_move(X, dt[:, 0], l11[:, 0], l21[:, 0], l22[:, 0], e, bounds, out)  # moved and mirrored
            for c, lo, hi, n_far in ((0, *bounds[:2], far[0]), (2, *bounds[2:], far[1])):
                if n_far:  # mirrored and still outside (an overshoot wider than the site): drawn anew
                    x = out[..., c]
                    x[(x < lo) | (x > hi)] = rng.uniform(lo, hi, n_far)
            return out
        return predict


class FloorChanges:
    """The plane's move, then each particle moves to another floor (uniformly chosen) with probability
    1 - exp(-dt / FLOOR_DWELL_S): a target changes floors rarely, and a wrong first floor recovers."""

    def __init__(self, plane: pf.PredictFn | None, geometry: Geometry, cfg: Callable[[], pf.FilterConfig]):
        self.plane = plane
        self.geometry = geometry
        self.floor_z = np.asarray(geometry.floor_z, float)
        self.cfg = cfg

    def __call__(self, X: np.ndarray, dt_s, rng: np.random.Generator) -> np.ndarray:
        out = self.plane(X, dt_s, rng) if self.plane is not None else pf.predict(X, dt_s, self.cfg(), rng)
        T, N = X.shape[:2]
        dt = np.broadcast_to(np.asarray(dt_s, float), (T,))[:, None]
        move = rng.random((T, N)) < -np.expm1(-dt / FLOOR_DWELL_S)
        if move.any():
            F = len(self.floor_z)
            cur = self.geometry.floor_of(out[..., 4][move])
            new = (cur + rng.integers(1, F, cur.shape)) % F
            out[..., 4][move] = self.floor_z[new]
        return out


class MotionModel:
    """A spec's motion bound to an engine: the first clouds (:meth:`init`), the prediction (``predict_fn``,
    None for :func:`blepos.core.pf.predict`), the wall test (``hook``, None without +walls), the soft floor
    constraint (:meth:`bounds_loglik`) and, on a site with floors, each target's floor (:meth:`floor_probs`).

    cfg: the engine's current configuration (the paper's prediction reads its Q).
    """

    def __init__(self, motion: Motion, geometry: Geometry, params: EngineParams, cfg: Callable[[], pf.FilterConfig],
                 bounds_sigma_m: float | None):
        self.geometry = geometry
        self.bounds_xy = tuple(float(b) for b in geometry.bounds_xy)
        walls = geometry.wall_array()
        self.hook = WallConstraint(walls) if motion.walls else None
        self._outline = walls if motion.walls and _closed_outline(walls, self.bounds_xy) else None
        self.bounds_sigma_m = bounds_sigma_m if motion.soft_bounds else None
        plane = motion.plane_predict(params, self.bounds_xy)
        self.floors = geometry.n_floors > 1
        self.predict_fn = FloorChanges(plane, geometry, cfg) if self.floors else plane
        self.state_dim = 5 if self.floors else 4
        self._floor_z = np.asarray(geometry.floor_z, float)

    def init(self, T: int, N: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """First clouds: uniform over the bounds (each particle on a floor drawn uniformly, on a site with
        floors), or over the site's outline with +walls."""
        if self._outline is None:
            X, lw = pf.init_uniform(T, N, self.bounds_xy, rng)
            if self.floors:
                X = np.concatenate([X, self._floor_z[rng.integers(0, len(self._floor_z), (T, N, 1))]], axis=-1)
            return X, lw
        X = np.empty((T, N, 4))
        for t in range(T):
            got = np.empty((0, 4))
            while len(got) < N:
                c, _ = pf.init_uniform(1, 2 * N, self.bounds_xy, rng)
                got = np.vstack([got, c[0][inside_outline(c[0][:, [0, 2]], self._outline)]])
            X[t] = got[:N]
        return X, np.full((T, N), -math.log(N))

    def bounds_loglik(self, X: np.ndarray) -> np.ndarray:
        """Soft floor constraint: -0.5 (d_out / bounds_sigma_m)^2, X (T, N, 4|5) -> (T, N); 0 without one."""
        if self.bounds_sigma_m is None:
            return np.zeros(X.shape[:2])
        xmin, xmax, ymin, ymax = self.bounds_xy
        dx = np.maximum(xmin - X[..., 0], 0.0) + np.maximum(X[..., 0] - xmax, 0.0)
        dy = np.maximum(ymin - X[..., 2], 0.0) + np.maximum(X[..., 2] - ymax, 0.0)
        return -0.5 * (dx * dx + dy * dy) / self.bounds_sigma_m**2

    def floor_probs(self, X: np.ndarray, lw: np.ndarray) -> np.ndarray | None:
        """Each target's probability of each floor: X (T, N, 5), lw (T, N) -> (T, F); None without floors."""
        if not self.floors:
            return None
        w = np.exp(pf.normalise(lw))
        f = self.geometry.floor_of(X[..., 4])
        return np.stack([(w * (f == k)).sum(-1) for k in range(len(self._floor_z))], axis=-1)


def _closed_outline(walls: np.ndarray, bounds_xy) -> bool:
    """Whether the walls draw a closed outline (the even-odd rule puts 10-99 % of the bounds inside)."""
    rng = np.random.default_rng(12345)
    xmin, xmax, ymin, ymax = bounds_xy
    P = rng.uniform([xmin, ymin], [xmax, ymax], (400, 2))
    share = float(np.mean(inside_outline(P, walls)))
    return 0.1 <= share <= 0.99
