"""Sparse (FITC) EP classifier.

References:
- with as many inducing inputs as training inputs allowed, the pivoted
  Cholesky selection stops once the residual variance is below 1e-12 sf^2,
  so FITC's prior equals the exact one (Q = K) to that level, and log Z_EP
  and the predictions must equal the dense Alg. 3.5 classifier's
  (blepos.core.gpc, itself checked against closed forms and quadrature in
  test_gpc.py) to the jitter's level;
- the analytic gradient (through V = L^-1 K_mn and lam, Z fixed) against
  central finite differences of log Z_EP (EP to tol 1e-12; step 1e-4, where
  the EP convergence noise, ~1e-9 in log Z, is well below the truncation);
- accuracy: on 4,000 synthetic readings (bench/core.py's generator, Table I
  path loss) the sparse model on all of them ranks held-out points at least
  as well as the dense model on a 1,000-point subsample, to 0.005 AUC
  (issue 8's acceptance rule).
"""

from __future__ import annotations

import numpy as np
import pytest

from blepos.tools.bench.core import synthetic_los_dataset
from blepos.core.ep import ep_posterior_low_rank
from blepos.core.gpc import GPClassifier
from blepos.core.metrics import roc_auc
from blepos.engine.model import LosModel, train_los_model
from blepos.core.pathloss import PathLoss
from blepos.core.sparse_gpc import SparseGPClassifier, _Fitc, _fitc_gradient, select_inducing


def test_all_inputs_inducing_equals_the_dense_classifier():
    X, y = synthetic_los_dataset(150, np.random.default_rng(1))
    hyp = dict(mean=-1.0, lengthscales=(10.0, 5.0), signal_std=3.0)
    dense = GPClassifier(**hyp, jitter=1e-6, tol=1e-10).fit(X, y, optimize=False)
    sp = SparseGPClassifier(**hyp, n_inducing=len(y), jitter=1e-6, tol=1e-10).fit(X, y, optimize_hyper=False)
    f = _Fitc(X, sp.Z_, np.array(hyp["lengthscales"]), hyp["signal_std"], 1e-6)
    assert f.lam.max() < 1e-4 * hyp["signal_std"] ** 2  # Q = K up to the jitter
    assert sp.log_marginal_likelihood() == pytest.approx(dense.log_marginal_likelihood(), abs=1e-4)
    Xt, _ = synthetic_los_dataset(300, np.random.default_rng(2))
    np.testing.assert_allclose(sp.predict_proba(Xt), dense.predict_proba(Xt), atol=1e-4)


def test_fitc_gradient_matches_finite_differences():
    X, y = synthetic_los_dataset(400, np.random.default_rng(0))
    Z = X[select_inducing(X, [10.0, 5.0], 3.0, 40)]

    def run(theta):
        f = _Fitc(X, Z, np.exp(theta[1:-1]), np.exp(theta[-1]), 1e-6)
        return f, ep_posterior_low_rank(f.low_rank(), y, theta[0], tol=1e-12, max_iter=2000)

    theta = np.array([-1.0, np.log(10.0), np.log(5.0), np.log(3.0)])
    f, ep = run(theta)
    g = _fitc_gradient(X, Z, f, ep)
    h = 1e-4
    fd = [(run(theta + h * e)[1].log_Z - run(theta - h * e)[1].log_Z) / (2 * h) for e in np.eye(4)]
    np.testing.assert_allclose(g, fd, rtol=1e-3, atol=1e-3)


def test_sparse_on_all_points_is_no_worse_than_dense_on_a_subsample():
    rng = np.random.default_rng(3)
    X, y = synthetic_los_dataset(4000, rng)
    Xt, yt = synthetic_los_dataset(10000, rng)
    idx = np.random.default_rng(4).choice(len(y), 1000, replace=False)
    dense = GPClassifier(random_state=0).fit(X[idx], y[idx])
    sp = SparseGPClassifier(n_inducing=150, random_state=0).fit(X, y)
    auc_d, auc_s = roc_auc(yt, dense.predict_proba(Xt)), roc_auc(yt, sp.predict_proba(Xt))
    print(f"\nAUC dense(1,000) {auc_d:.4f}, sparse(4,000, m=150) {auc_s:.4f}")
    assert auc_s >= auc_d - 0.005
    assert sp.optimizer_result_["n_eval"] >= 1 and sp.converged


def test_save_load_and_los_model_round_trip(tmp_path):
    X, y = synthetic_los_dataset(1500, np.random.default_rng(5))
    model = train_los_model(X, y, PathLoss(), rng=np.random.default_rng(0), sparse=True, n_inducing=60)
    assert isinstance(model.classifier, SparseGPClassifier) and model.summary["classifier"] == "sparse-fitc-ep"
    path = model.save(tmp_path / "m.npz")
    back = LosModel.load(path)
    assert isinstance(back.classifier, SparseGPClassifier) and back.version == model.version
    Xt, _ = synthetic_los_dataset(500, np.random.default_rng(6))
    np.testing.assert_array_equal(back.classifier.predict_proba(Xt), model.classifier.predict_proba(Xt))
    assert back.classifier.log_marginal_likelihood() == pytest.approx(model.classifier.log_marginal_likelihood())
    with pytest.raises(RuntimeError):
        SparseGPClassifier().predict_proba(Xt)
