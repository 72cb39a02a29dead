"""Self-calibration: the building's static radio parameters, learned from live traffic without truth
(``+selfcal``).

Per reading of anchor k at a particle x the model is

    r_k = mu0_k(x) + delta + g_k - 10 dgamma L_k(x) + u + e_k,   L_k = log10(d_k / d0),

mu0 the spec's mean on the parameters it runs with (the site file's without a calibration), delta a
reference-power offset shared by the tags, g_k anchor k's gain offset, dgamma the path-loss exponent's
departure from the mean's, u ~ N(0, tau^2) an offset of one epoch (a body, the tag's momentary power) and
e_k ~ N(0, s_k^2) the mean's spread.

- dgamma runs over a grid (the exponents :data:`GAMMA_GRID` without a calibration; only the calibrated
  exponent with one). Each grid value keeps a Gaussian posterior over beta = [delta, g_1..g_K] in
  information form, from the prior N(0, diag(sd_offset^2, sd_gain^2, ...)): gains shrink towards zero.
- After each filter step the readings and the filter's posterior cloud give pseudo-observations
  y_k = E[r_k - mu0_k + 10 dgamma L_k] with variance s_k^2 + Var[...] (the cloud's spread enters as
  errors in the regressor), u integrated out (Sherman-Morrison), each reading down-weighted when it is
  far from the prediction (Huber: NLOS readings are biased weak). That is a conjugate update: closed
  form, no iteration.
- The grid values are weighed by how well the best particle of the predicted cloud explains the
  epoch's readings under each value's prediction (a prequential profile likelihood, tempered like the
  filter's), plus a Gaussian prior on the exponent centred on the mean's.
- The filter runs on the best value: its line (a + delta + g_k, gamma + dgamma), and per epoch a common
  offset with the posterior's remaining variance plus tau^2, integrated out. A group's first
  ``burn_in_epochs`` integrate that offset under a flat prior, exactly as ``+relative`` does: a fresh
  deployment localises on the readings' differences while it learns, and the learned level only then
  moves the cloud (without it, a cloud that settled on the wrong side of the building could teach the
  learner an offset that keeps it there).

State is kept per calibration group (all live targets share one; an offline run of R independent
runs gives each its own), and serialises with :meth:`SelfCalibration.to_dict`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import special

from blepos.core.pathloss import PathLoss
from blepos.engine.kernels import profile_loglik, selfcal_information, silence_loglik

__all__ = ["GAMMA_GRID", "SelfCalibration", "SelfCalSettings"]

GAMMA_GRID = (1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5)
"""Path-loss exponents self-calibration weighs without a calibration: free space (2) to dense offices and
through-floor links (4 and more) (Rappaport, Wireless Communications, Table 4.2)."""


@dataclass(frozen=True)
class SelfCalSettings:
    """Prior and noise of self-calibration (dB; the exponent's prior sd is unitless)."""

    sd_offset_db: float = 8.0  # how far a site file's reference power may be off
    sd_gain_db: float = 2.0  # spread of the anchors' gain offsets (mounting, enclosure, hardware)
    tau_db: float = 2.0  # prior of an epoch's common offset beyond the static one (learned, see tau2)
    tau_prior_epochs: float = 20.0  # weight of tau_db's prior, in epochs
    tau_min_db: float = 0.5  # the least an epoch's common offset may vary
    burn_in_epochs: float = 120.0  # a group's first epochs run with a flat-prior epoch offset (as +relative):
    # the cloud settles on the readings' differences before the learned level may move it
    sd_gamma: float = 1.5  # the exponent's prior about the mean's: wide, since indoor exponents run from 1.6 to 3.5
    # and more (Rappaport, Table 4.2) and a site file's exponent is often a guess
    huber_k: float = 2.5  # standardised residual beyond which a reading is down-weighted
    subset: int = 48  # particles of a cloud the learner reads (moments and the profile)
    epochs_per_sample: float = 30.0  # consecutive epochs' errors are correlated (a walker's shadowing, the
    # filter's own error): this many count as one independent observation


class SelfCalibration:
    """The posterior of the static radio parameters for each calibration group (see the module docstring).

    gamma_k: (K,) the exponents of the mean's line; fitted: the line came from a calibration (the
    exponent is then kept, the offset and gains refine it with tighter priors); temperature: the
    filter's likelihood temperature; outlier_share: the dB models' outlier weight.
    """

    def __init__(self, gamma_k: np.ndarray, *, fitted: bool, temperature: float, outlier_share: float,
                 settings: SelfCalSettings | None = None, outlier_span_db: float = 60.0):
        s = self.settings = settings or SelfCalSettings()
        self.K = K = len(gamma_k)
        self.P = K + 1
        g0 = float(np.median(gamma_k))
        self.dgamma = np.zeros(1) if fitted else np.array(GAMMA_GRID) - g0
        self.G = len(self.dgamma)
        sd_off, sd_gain = (s.sd_offset_db, s.sd_gain_db) if not fitted else (s.sd_offset_db / 2, s.sd_gain_db / 2)
        self._prior = np.diag([1.0 / sd_off**2] + [1.0 / sd_gain**2] * K)
        self._log_prior = -0.5 * (self.dgamma / s.sd_gamma) ** 2
        self.temperature = float(temperature)
        self.eps = float(outlier_share)
        self.span = float(outlier_span_db)
        self.groups: dict[str, int] = {}
        self.lam = np.zeros((0, self.G, self.P, self.P))
        self.eta = np.zeros((0, self.G, self.P))
        self.score = np.zeros((0, self.G))
        self.n = np.zeros(0, np.int64)
        self.beta = np.zeros((0, self.G, self.P))
        self.var0 = np.zeros((0, self.G))
        self._tau_stats = np.zeros((0, 3))  # per slot: sum c^2, sum of c's sampling variance, epochs

    # ---- groups
    def slots(self, groups) -> np.ndarray:
        """Each group's slot (T,), new groups starting from the prior."""
        out = np.empty(len(groups), np.intp)
        for t, g in enumerate(groups):
            s = self.groups.get(g)
            if s is None:
                s = self.groups[g] = len(self.groups)
                self._grow()
            out[t] = s
        return out

    def _grow(self) -> None:
        self.lam = np.concatenate([self.lam, np.broadcast_to(self._prior, (1, self.G, self.P, self.P))])
        self.eta = np.concatenate([self.eta, np.zeros((1, self.G, self.P))])
        self.score = np.concatenate([self.score, self._log_prior[None].copy()])
        self.n = np.concatenate([self.n, np.zeros(1, np.int64)])
        self.beta = np.concatenate([self.beta, np.zeros((1, self.G, self.P))])
        self.var0 = np.concatenate([self.var0, np.full((1, self.G), 1.0 / self._prior[0, 0])])
        self._tau_stats = np.concatenate([self._tau_stats, np.zeros((1, 3))])

    def tau2(self, slots: np.ndarray) -> np.ndarray:
        """Each slot's variance of an epoch's common offset (T,), dB^2: the epochs' mean residuals about the
        estimate, less their sampling variance, with tau_db as a prior worth tau_prior_epochs epochs."""
        st = self.settings
        c2, v, n = self._tau_stats[slots].T
        n0 = st.tau_prior_epochs
        return np.maximum(st.tau_min_db**2, (c2 - v + n0 * st.tau_db**2) / (n + n0))

    def best(self, slots: np.ndarray) -> np.ndarray:
        """Each slot's grid index in use (T,)."""
        return np.argmax(self.score[slots], axis=-1)

    # ---- what the filter runs on
    def line(self, slots: np.ndarray, idx: np.ndarray, line_k: PathLoss) -> tuple[PathLoss, np.ndarray]:
        """The mean's line (T, 1, K) of anchors idx (T, K) with the learned offset, gains and exponent,
        and the precision (T, 1, 1) of the epoch's remaining common offset (posterior variance + tau^2)."""
        j = self.best(slots)
        beta = self.beta[slots, j]  # (T, P)
        a = line_k.a_dbm + (beta[:, 0, None] + np.take_along_axis(beta[:, 1:], idx, -1))[:, None, :]
        gam = line_k.gamma + self.dgamma[j][:, None, None]
        prec = 1.0 / (self.var0[slots, j] + self.tau2(slots))
        prec = np.where(self.n[slots] < self.settings.burn_in_epochs, 0.0, prec)
        return PathLoss.checked_rows(a, gam, line_k.sigma_db, line_k.d0_m), prec[:, None, None]

    # ---- learning
    def update(self, slots: np.ndarray, idx: np.ndarray, r: np.ndarray, mask: np.ndarray, s_k: np.ndarray,
               mu0_pred: np.ndarray, L_pred: np.ndarray, mu0_post: np.ndarray, L_post: np.ndarray,
               w_post: np.ndarray, dtype="float64", silent=None) -> None:
        """One epoch per row: idx, r, mask (T, K); s_k (T, K) the mean's spread; mu0_* and L_* (T, M, K) the
        mean on the base line and log10(d / d0) at M particles of the predicted (profile) and posterior
        (moments, weights w_post (T, M) summing to 1) clouds. ``dtype``: of the profile's (T, G, M, K)
        arithmetic (the filter's likelihood dtype); the moments and the posterior are float64."""
        st = self.settings
        T, K = idx.shape
        G = self.G
        m = mask.astype(float)
        dg = self.dgamma  # (G,)
        # ---- prequential profile score of each grid value, before this epoch's update
        beta = self.beta[slots]  # (T, G, P)
        pred = beta[:, :, 0, None] + np.take_along_axis(beta[:, :, 1:], np.broadcast_to(idx[:, None], (T, G, K)),
                                                        -1)  # (T, G, K)
        wk = m / s_k**2  # (T, K)
        tau2 = self.tau2(slots)  # (T,)
        var0 = self.var0[slots]  # (T, G)
        prec_off = 1.0 / (var0 + tau2[:, None])  # (T, G)
        W = wk.sum(-1)  # (T,)
        # the scaled residuals h_k (e_k - c), h = 1 / (sqrt(2) s_k) (0 where no reading), at each particle of
        # the subset under each grid value: e = r - mu0 - pred + 10 dgamma L, and the epoch's common offset
        # c = sum_k wk_k e_k / (prec_off + W), which is linear in e's three parts. The (T, G, K, M) values are
        # one compiled pass in ``dtype`` (:func:`blepos.engine.kernels.profile_loglik`).
        ft = np.dtype(dtype)
        h = np.where(mask, math.sqrt(0.5) / s_k, 0.0)  # (T, K)
        base = r[..., None] - np.swapaxes(mu0_pred, 1, 2)  # (T, K, M)
        Lp = np.swapaxes(L_pred, 1, 2).astype(float)
        den = prec_off + W[:, None]  # (T, G)
        c = ((wk[:, None, :] @ base) - (pred * wk[:, None]).sum(-1)[..., None]
             + 10.0 * dg[None, :, None] * (wk[:, None, :] @ Lp)) / den[..., None]  # (T, G, M)
        M = Lp.shape[-1]
        if self.eps > 0:  # log((1 - eps) N(u) / s + eps / span) as log(a exp(-u^2 / 2) + b), a = 0, b = 1 unread
            a = np.where(mask, (1.0 - self.eps) / (s_k * math.sqrt(2.0 * math.pi)), 0.0).astype(ft)
            b = np.where(mask, self.eps / self.span, 1.0).astype(ft)
        else:
            a, b = np.zeros((T, K), ft), np.ones((T, K), ft)
        ll = np.empty((T, G, M), ft)
        as_ft = lambda v: np.ascontiguousarray(v, ft)  # noqa: E731
        profile_loglik(as_ft(base), as_ft(Lp), as_ft(pred), as_ft(c), as_ft(10.0 * dg), as_ft(h), a, b, self.eps > 0,
                       ll)
        ll = ll.astype(float) - 0.5 * prec_off[:, :, None] * c * c
        if silent is not None:  # the silent anchors' censored readings under each grid value
            sil, s_s, mu0_s, L_s = silent  # Silence; (T, J); (T, M, J) at the predicted subset
            J = sil.idx.shape[1]
            pred_s = beta[:, :, 0, None] + np.take_along_axis(beta[:, :, 1:], np.broadcast_to(sil.idx[:, None],
                                                                                             (T, G, J)), -1)
            mu_s = (np.swapaxes(mu0_s, 1, 2)[:, None].astype(float) + pred_s[..., None]
                    - 10.0 * dg[None, :, None, None] * np.swapaxes(L_s, 1, 2)[:, None] + c[:, :, None, :])
            TG = (T * G, J)
            inv_s = np.broadcast_to(np.where(sil.mask, 1.0 / s_s, 0.0)[:, None], (T, G, J)).reshape(TG)
            hear = np.broadcast_to(np.where(sil.mask, sil.hear, 0.0)[:, None], (T, G, J)).reshape(TG)
            ll_s = np.zeros((T * G, M))  # in the profile's dtype, as its heard readings
            silence_loglik(as_ft((sil.floor_dbm - mu_s).reshape(T * G, J, M)), np.zeros((T * G, M), ft),
                           as_ft(inv_s), as_ft(hear), ll_s)
            ll = ll + ll_s.reshape(T, G, M)
        best = ll.max(-1) - 0.5 * np.log1p(W[:, None] / prec_off)  # (T, G)
        np.add.at(self.score, slots, best / (self.temperature * st.epochs_per_sample))
        # ---- conjugate update of each grid value's [delta, gains]
        # C^-1 = diag(prec) - prec prec' / sc, sc = 1 / tau^2 + sum prec (the epoch offset integrated out,
        # Sherman-Morrison), seen through H = [m, m one-hot(idx)] (columns [offset, 1 + idx_k]):
        #   H' C^-1 H = D - w w' / sc,  w = H' prec = [sum prec, prec_k at 1 + idx_k],
        #   D = H' diag(prec) H: w in row 0, in column 0 and on the diagonal;
        #   H' C^-1 y = v - w (prec . y) / sc,  v = H' (prec y) = [prec . y, prec_k y_k at 1 + idx_k].
        # Summed over a slot's epochs, D and v are sums of w and v, and the outer products sums of
        # (w / sqrt(sc)) (w / sqrt(sc))' (:func:`blepos.engine.kernels.selfcal_information`, which also adds
        # the epoch's common residual under the grid value in use to what tau^2 is learned from). An unread
        # slot's column is a spare one (P), dropped at the end.
        f = 1.0 / st.epochs_per_sample
        P, Q = self.P, self.P + 1
        col = np.where(mask, idx + 1, P).astype(np.intp)  # (T, K)
        u, inv = np.unique(slots, return_inverse=True)
        U = len(u)
        outer, wsum, vsum = np.zeros((U, G, Q, Q)), np.zeros((U, G, Q)), np.zeros((U, G, Q))
        jb = np.argmax(self.score[slots], -1)
        r_info = r
        if silent is not None:  # heard readings without the bias that being heard gives them
            r_info = self._untruncated(r, mask, s_k, mu0_post, L_post, w_post, pred, jb, silent[0].floor_dbm)
        selfcal_information(np.ascontiguousarray(r_info[:, None, :] - mu0_post), np.ascontiguousarray(L_post, float),
                            np.ascontiguousarray(w_post, float), dg, np.ascontiguousarray(s_k**2, float),
                            np.ascontiguousarray(pred), tau2, np.ascontiguousarray(var0), np.ascontiguousarray(m),
                            float(st.huber_k), jb, col, inv.astype(np.intp), self._tau_stats,
                            np.asarray(slots, np.intp), outer, wsum, vsum)
        D = np.zeros((U, G, Q, Q))
        D[..., 0, :] = wsum
        D[..., :, 0] = wsum
        D[..., np.arange(Q), np.arange(Q)] = wsum
        self._add(u, (f * (D - outer))[..., :P, :P], (f * vsum)[..., :P], np.bincount(inv, minlength=U))

    def _untruncated(self, r, mask, s_k, mu0_post, L_post, w_post, pred, jb, floor_dbm: float) -> np.ndarray:
        """The readings r (T, K) less the bias that being heard gives them: only a reading above the floor is
        reported, so a heard reading of mean mu exceeds it by s lambda((mu - floor) / s) on average (lambda
        the inverse Mills ratio, the truncated normal's mean). mu: the estimate's prediction under the grid
        value in use (jb (T,)), averaged over the posterior subset. Without it, where most readings sit near
        the floor (a quiet tag, a large building), the learner takes the lucky strong ones for the level."""
        T = len(r)
        pj = pred[np.arange(T), jb]  # (T, K)
        mu = np.einsum("tm,tmk->tk", w_post, mu0_post + pj[:, None, :]
                       - 10.0 * self.dgamma[jb][:, None, None] * L_post)
        a = (mu - floor_dbm) / s_k
        lam = np.exp(-0.5 * a * a - 0.5 * math.log(2.0 * math.pi) - special.log_ndtr(a))
        return np.where(mask, r - s_k * lam, r)

    def _add(self, u: np.ndarray, dlam: np.ndarray, deta: np.ndarray, epochs) -> None:
        """Add each of the distinct slots u its summed information dlam (U, G, P, P), deta (U, G, P) and
        epochs, and solve its posterior (:meth:`_solve`)."""
        self.lam[u] += dlam
        self.eta[u] += deta
        self.n[u] += epochs
        self._solve(u)

    def _solve(self, u: np.ndarray) -> None:
        """The posterior mean (beta) and offset variance (var0) of slots u from their information form."""
        rhs = np.zeros(self.eta[u].shape + (2,))
        rhs[..., 0] = self.eta[u]
        rhs[..., 0, 1] = 1.0
        sol = np.linalg.solve(self.lam[u], rhs)
        self.beta[u] = sol[..., 0]
        self.var0[u] = sol[..., 0, 1]

    # ---- reporting and persistence
    def summary(self, group: str = "") -> dict | None:
        """The estimate of one group: offset and its sd (dB), exponent (None: the calibration's), gains (dB,
        one per anchor), epochs learned from; None for a group that has seen nothing."""
        s = self.groups.get(group)
        if s is None:
            return None
        j = int(self.best(np.array([s]))[0])
        b = self.beta[s, j]
        return {"offset_db": round(float(b[0]), 2), "offset_sd_db": round(math.sqrt(float(self.var0[s, j])), 2),
                "gamma_delta": round(float(self.dgamma[j]), 3), "gains_db": np.round(b[1:], 2).tolist(),
                "epoch_offset_sd_db": round(math.sqrt(float(self.tau2(np.array([s]))[0])), 2),
                "epochs": int(self.n[s])}

    def to_dict(self) -> dict:
        return {"groups": dict(self.groups), "dgamma": self.dgamma.tolist(), "lam": self.lam.tolist(),
                "tau_stats": self._tau_stats.tolist(),
                "eta": self.eta.tolist(), "score": self.score.tolist(), "n": self.n.tolist()}

    def load_dict(self, data: dict) -> None:
        """Restore :meth:`to_dict`'s state; raises ValueError when it belongs to other anchors or grid."""
        lam = np.asarray(data["lam"], float)
        if lam.shape[1:] != (self.G, self.P, self.P) or not np.allclose(data["dgamma"], self.dgamma):
            raise ValueError(f"self-calibration state of shape {lam.shape[1:]} does not fit this engine's "
                             f"{(self.G, self.P, self.P)}")
        self.groups = {str(k): int(v) for k, v in data["groups"].items()}
        self.lam, self.eta = lam, np.asarray(data["eta"], float)
        self.score, self.n = np.asarray(data["score"], float), np.asarray(data["n"], np.int64)
        self._tau_stats = np.asarray(data["tau_stats"], float).reshape(-1, 3)
        self.beta = np.zeros_like(self.eta)
        self.var0 = np.zeros(self.score.shape)
        if len(self.groups):
            self._solve(np.arange(len(self.n)))
