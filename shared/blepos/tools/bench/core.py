"""`blepos bench core`: the numerical core against the tools people use today.

1. GPC training with hyperparameter optimisation on 1,000 2-D points: blepos
   vs GPy's EP classifier and scikit-learn's GaussianProcessClassifier
   (Laplace), seconds and AUC on 20,000 test points.
2. Decision-surface lookup (bilinear on a regular grid) vs the paper's
   kd-tree nearest-neighbour lookup (scipy cKDTree on the same grid).
3. The live tracker step (the localizer's own: :class:`blepos.engine.tracker.Tracker`
   over the engine) at 1,000 targets and 10 anchors, one core: first the
   default spec (what a user's localizer runs without a model), every
   beacon heard, then hearing the 4 strongest (6 silent anchors scored),
   and the same with the silences not scored, then PFG-C
   (100 particles, the paper's filter with the classifier); then the bare
   PFG-C update (``pf.step``), one target and 1,000 targets batched.

The baselines come from the optional ``bench`` extra (``pip install
-e ".[bench]"``); a missing one is reported as such, never faked.
"""

from __future__ import annotations

import gc
import json
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from blepos.core.gpc import GPClassifier
from blepos.core.metrics import roc_auc
from blepos.core.geometry import anchor_distances
from blepos.core.pathloss import PathLoss
from blepos.core.surface import DecisionSurface


def synthetic_los_dataset(n: int, rng: np.random.Generator):
    """(rssi_dbm, distance_m) pairs labelled LOS (+1) / NLOS (-1) from the Table I path-loss model.

    LOS: rssi = model(d) + N(0, 3^2); NLOS: extra 8 dB attenuation and N(0, 5^2)
    (a wall or a body in the way); 50/50 classes, d ~ U(0.5, 12) m, RSSI
    rounded to integers as receivers report it.
    """
    model = PathLoss()
    d = rng.uniform(0.5, 12.0, n)
    los = rng.uniform(size=n) < 0.5
    rssi = model.mean_dbm(d) + np.where(los, rng.normal(0, 3.0, n), -8.0 + rng.normal(0, 5.0, n))
    X = np.column_stack([np.round(rssi), d])
    return X, np.where(los, 1.0, -1.0)


@dataclass
class Row:
    task: str
    blepos: float | None
    baseline_name: str
    baseline: float | None
    unit: str
    target: str
    extra: dict = field(default_factory=dict)

    @property
    def ratio(self) -> float | None:
        if self.blepos is None or self.baseline is None or self.blepos <= 0:
            return None
        return self.baseline / self.blepos


def _timed(fn, repeat: int = 1):
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench_gpc(n_train: int = 1000, n_test: int = 20000, seed: int = 0, log=print) -> list[Row]:
    rng = np.random.default_rng(seed)
    X, y = synthetic_los_dataset(n_train, rng)
    Xt, yt = synthetic_los_dataset(n_test, rng)
    rows = []
    log(f"[gpc] training blepos EP classifier on {n_train} points ...")
    t_b, clf = _timed(lambda: GPClassifier(random_state=seed).fit(X, y))
    auc_b = roc_auc(yt, clf.predict_proba(Xt))
    log(f"[gpc] blepos: {t_b:.2f} s, AUC {auc_b:.4f}, hyper {clf.hyperparameters}")
    results = {"blepos": (t_b, auc_b)}
    try:
        import GPy  # noqa: F401

        log("[gpc] training GPy GPClassification (EP) ...")

        def gpy_fit():
            import GPy

            kern = GPy.kern.RBF(2, ARD=True, lengthscale=np.ptp(X, 0) * 0.2)
            mf = GPy.mappings.Constant(2, 1)
            m = GPy.models.GPClassification(X, (y[:, None] > 0).astype(float), kernel=kern, mean_function=mf)
            m.optimize(messages=False)
            return m

        t_g, m = _timed(gpy_fit)
        auc_g = roc_auc(yt, m.predict(Xt)[0].ravel())
        results["GPy EP"] = (t_g, auc_g)
        log(f"[gpc] GPy: {t_g:.2f} s, AUC {auc_g:.4f}")
    except ImportError as exc:
        log(f"[gpc] GPy not installed ({exc}); pip install -e '.[bench]'")
        results["GPy EP"] = (None, None)
    try:
        from sklearn.gaussian_process import GaussianProcessClassifier
        from sklearn.gaussian_process.kernels import RBF, ConstantKernel

        log("[gpc] training scikit-learn GaussianProcessClassifier (Laplace) ...")

        def sk_fit():
            kern = ConstantKernel(1.0) * RBF(length_scale=np.ptp(X, 0) * 0.2)
            return GaussianProcessClassifier(kern, n_restarts_optimizer=0, random_state=seed).fit(X, y)

        t_s, sk = _timed(sk_fit)
        auc_s = roc_auc(yt, sk.predict_proba(Xt)[:, 1])
        results["scikit-learn"] = (t_s, auc_s)
        log(f"[gpc] scikit-learn: {t_s:.2f} s, AUC {auc_s:.4f}")
    except ImportError as exc:
        log(f"[gpc] scikit-learn not installed ({exc}); pip install -e '.[bench]'")
        results["scikit-learn"] = (None, None)
    for name, target in (("GPy EP", ">= 10x faster, AUC within 0.005"), ("scikit-learn", ">= 3x faster")):
        t, a = results[name]
        rows.append(Row(f"GPC fit+optimise, n={n_train}", t_b, name, t, "s", target,
                        {"auc_blepos": auc_b, "auc_baseline": a,
                         "auc_diff": None if a is None else auc_b - a}))
    return rows


def bench_surface(seed: int = 0, log=print) -> list[Row]:
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    X, y = synthetic_los_dataset(300, rng)
    clf = GPClassifier(n_restarts=0, random_state=seed).fit(X, y)
    surf = DecisionSurface.from_classifier(clf)
    R, D = np.meshgrid(surf.rssi_grid.values, surf.distance_grid.values, indexing="ij")
    # the paper's kd-tree over the sampled surface; axes scaled by the grid steps
    scale = np.array([surf.rssi_grid.step, surf.distance_grid.step])
    tree = cKDTree(np.column_stack([R.ravel(), D.ravel()]) / scale)
    values = surf.P.ravel()
    rows = []
    for label, n in (("100 particles x 10 anchors", 1000), ("10^6 queries", 1_000_000)):
        q = np.column_stack([rng.uniform(-105, -35, n), rng.uniform(0, 25, n)])
        reps = 200 if n == 1000 else 3
        t_s, _ = _timed(lambda: surf.lookup(q[:, 0], q[:, 1]), repeat=reps)
        t_k, _ = _timed(lambda: values[tree.query(q / scale)[1]], repeat=reps)
        log(f"[surface] {label}: bilinear {t_s * 1e3:.3f} ms, cKDTree {t_k * 1e3:.3f} ms")
        rows.append(Row(f"surface lookup, {label}", t_s, "cKDTree NN", t_k, "s", ">= 10x faster"))
    return rows


def bench_pf(seed: int = 0, log=print, n_anchors: int = 10, n_particles: int = 100) -> list[Row]:
    """The live tracker step of the default spec and of PFG-C (:func:`bench_tracker`, the first rows), then
    the bare PFG-C update: one target, and 1,000 targets batched in one step call."""
    from blepos.core import pf
    from blepos.core.surface import interp_curves

    rng = np.random.default_rng(seed)
    X0, y0 = synthetic_los_dataset(300, rng)
    clf = GPClassifier(n_restarts=0, random_state=seed).fit(X0, y0)
    surf = DecisionSurface.from_classifier(clf)
    model = PathLoss()
    cfg = pf.make_config("PFG-C", n_particles=n_particles)
    anchors = np.column_stack([rng.uniform(0, 20, n_anchors), rng.uniform(0, 20, n_anchors), np.full(n_anchors, 2.5)])
    rows = []
    rates = {}
    for T in (1, 1000):
        X, lw = pf.init_uniform(T, n_particles, (0, 20, 0, 20), rng)
        truth = rng.uniform(0, 20, (T, 2))
        d = anchor_distances(truth[:, :1], truth[:, 1:], 1.0, anchors)
        rssi = model.mean_dbm(d) + rng.normal(0, 4, d.shape)
        z = model.range_m(rssi)
        mask = np.ones((T, n_anchors), bool)
        curves = surf.slice_at(rssi.ravel()).reshape(T, n_anchors, -1)
        grid = surf.distance_grid

        def los_fn(dist):
            return interp_curves(curves, grid, dist)

        steps = 200 if T == 1 else 10
        pf.step(X, lw, 0.14, anchors, z, mask, cfg, rng, los_fn)  # warm-up
        t0 = time.perf_counter()
        for _ in range(steps):
            X, lw, _info = pf.step(X, lw, 0.14, anchors, z, mask, cfg, rng, los_fn)
        dt = time.perf_counter() - t0
        rates[T] = T * steps / dt
        log(f"[pf] PFG-C, {T} target(s) x {n_particles} particles x {n_anchors} anchors: "
            f"{rates[T]:,.0f} target-updates/s ({dt / steps * 1e3:.3f} ms per step call)")
    rows.append(Row("PFG-C updates (pf.step), 1 target", rates[1], "-", None, "updates/s", "-"))
    rows.append(Row("PFG-C updates (pf.step), 1,000 targets batched", rates[1000], "1 target", rates[1],
                    "updates/s", "-"))
    return bench_tracker(anchors, surf, model, seed, log, n_particles) + rows


def bench_tracker(anchors, surf, model, seed: int, log, n_particles: int = 100) -> list[Row]:
    """The localizer's own step: blepos.engine.tracker.Tracker over the engine as the service builds it (float32
    likelihood, Tracker's group caps, the NLOS pass at the estimate), 1,000 targets with a new epoch each
    per update call: the default spec first (the site's path loss, its own particle count; with +selfcal
    every target feeds the one live calibration group), with every beacon heard, then with the 4 strongest
    heard (the other 6 are silences the default scores) and the same without scoring them, then PFG-C
    with its LOS curves."""
    from blepos.engine import Engine, EngineParams, Geometry, default_spec
    from blepos.engine.tracker import Epoch, Tracker

    rng = np.random.default_rng(seed + 1)
    K = len(anchors)
    ids = tuple(f"a{k}" for k in range(K))
    geo = Geometry(ids, anchors, (0.0, 20.0, 0.0, 20.0), np.zeros((0, 4)), 1.0)
    row = model.rows(K)
    T = 1000
    truth = rng.uniform(0, 20, (T, 2))
    d = anchor_distances(truth[:, :1], truth[:, 1:], 1.0, anchors)
    rssi = model.mean_dbm(d) + rng.normal(0, 4, d.shape)
    z = model.range_m(rssi)
    curves = surf.slice_at(rssi.ravel()).reshape(T, K, -1).astype(np.float32)
    every = np.tile(np.arange(K), (T, 1))
    strongest = np.sort(np.argsort(-rssi, axis=1)[:, :4], axis=1)  # a sparse building: 4 of the beacons heard
    out = []
    spec0 = default_spec(geo)
    for spec, n, heard, silences, what in (
            (spec0, None, every, None, ""),
            (spec0, None, strongest, None, f", 4 of {K} beacons heard"),
            (spec0, None, strongest, False, f", 4 of {K} beacons heard, silences not scored"),
            ("PFG-C", n_particles, every, None, "")):
        tr = eng = None
        gc.collect()  # each spec starts from a clean heap, whichever ran before it
        eng = Engine(spec, EngineParams(ids, row, row), geo, n_particles=n, likelihood_dtype="float32")
        tr = Tracker.from_engine(eng, rng, silences)
        c = spec == "PFG-C"
        steps = 5
        rate = 0.0
        for step in range(steps + 1):  # the first call creates the targets (not timed)
            epochs = [Epoch(f"t{t}", 0.14 * step, heard[t], z[t, heard[t]], curves[t] if c else None,
                            surf.distance_grid if c else None, rssi[t, heard[t]]) for t in range(T)]
            t0 = time.perf_counter()
            tr.update(epochs)
            if step:
                rate += time.perf_counter() - t0
        rate = T * steps / rate
        log(f"[pf] live tracker step, {spec}{what}, {T} targets x {eng.cfg.n_particles} particles x {K} anchors: "
            f"{rate:,.0f} target-updates/s")
        out.append(Row(f"live tracker step, {spec} ({eng.cfg.n_particles} particles){what}, 1,000 targets", rate,
                       "-", None, "updates/s", ">= 20,000 /s" if c else ">= 30,000 /s"))
    return out


def format_rows(rows: list[Row]) -> str:
    head = "| task | blepos | baseline | baseline value | speed-up | target | notes |\n|---|---|---|---|---|---|---|"
    lines = [head]
    for r in rows:
        def fmt(v):
            if v is None:
                return "n/a"
            return f"{v * 1e3:.3f} ms" if v < 0.1 else f"{v:.2f} s"
        ratio = "n/a" if r.ratio is None else f"{r.ratio:.1f}x"
        notes = ", ".join(f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in r.extra.items())
        if r.unit == "updates/s":
            lines.append(f"| {r.task} | {r.blepos:,.0f} /s | {r.baseline_name} | "
                         f"{'n/a' if r.baseline is None else f'{r.baseline:,.0f} /s'} | "
                         f"{'n/a' if r.baseline is None else f'{r.blepos / r.baseline:.1f}x'} | {r.target} | {notes} |")
        else:
            lines.append(f"| {r.task} | {fmt(r.blepos)} | {r.baseline_name} | {fmt(r.baseline)} | {ratio} | {r.target} | {notes} |")
    return "\n".join(lines)


def main(argv=None, out=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="blepos bench core", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", choices=["gpc", "surface", "pf"], action="append",
                   help="run only these parts (repeatable); default all")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="also write the rows as JSON to this file")
    args = p.parse_args(argv)
    parts = args.only or ["gpc", "surface", "pf"]
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    threads = {k: os.environ[k] for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
               if k in os.environ}
    log(f"blepos bench core on {os.cpu_count()} cores, numpy {np.__version__}, load average "
        f"{os.getloadavg()[0]:.2f} (a busy machine skews the ratios: run it alone), "
        f"BLAS thread settings {threads or 'library defaults'}")
    rows: list[Row] = []
    if "gpc" in parts:
        rows += bench_gpc(seed=args.seed, log=log)
    if "surface" in parts:
        rows += bench_surface(seed=args.seed, log=log)
    if "pf" in parts:
        rows += bench_pf(seed=args.seed, log=log)
    print(format_rows(rows), file=out or sys.stdout)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump([r.__dict__ | {"ratio": r.ratio} for r in rows], fh, indent=2, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
