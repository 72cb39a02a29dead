"""`blepos bench gpc-sparse`: the sparse FITC-EP classifier against the dense EP classifier.

Data: bench/core.py's synthetic readings (Table I path loss; NLOS 8 dB
weaker with more spread), AUC on 20,000 held-out points. Rows:

- n = 1,000: dense and sparse on the same points;
- n = 30,000 (a calibration campaign's size): sparse on all of them; the
  dense reference is trained on a random 1,000-point subsample, as the
  paper did (a dense GP on 30,000 points needs a 7.2 GB kernel matrix and
  about 9e12 flops per Cholesky, per optimiser step).

Targets (issue 8): 30,000 points in under 60 s, AUC no worse than the dense
model on the 1,000-point subsample.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

TARGET_S = 60.0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="blepos bench gpc-sparse", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="1000,30000", help="training set sizes")
    p.add_argument("--inducing", type=int, default=200, help="inducing inputs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)

    from blepos.core.gpc import GPClassifier
    from blepos.core.metrics import roc_auc
    from blepos.core.sparse_gpc import SparseGPClassifier

    from blepos.tools.bench.core import synthetic_los_dataset

    say = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    say(f"blepos bench gpc-sparse on {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    rng = np.random.default_rng(args.seed)
    Xt, yt = synthetic_los_dataset(20000, rng)
    rows = []
    for n in [int(s) for s in args.sizes.split(",")]:
        X, y = synthetic_los_dataset(n, np.random.default_rng(args.seed + n))
        sub = np.random.default_rng(args.seed).choice(n, min(n, 1000), replace=False)
        t = time.perf_counter()
        dense = GPClassifier(random_state=args.seed).fit(X[sub], y[sub])
        t_d = time.perf_counter() - t
        auc_d = roc_auc(yt, dense.predict_proba(Xt))
        say(f"[gpc-sparse] n={n}: dense on {len(sub)} points {t_d:.2f} s, AUC {auc_d:.4f}")
        t = time.perf_counter()
        sp = SparseGPClassifier(n_inducing=args.inducing, random_state=args.seed).fit(X, y)
        t_s = time.perf_counter() - t
        auc_s = roc_auc(yt, sp.predict_proba(Xt))
        say(f"[gpc-sparse] n={n}: sparse on {n} points (m={len(sp.Z_)}) {t_s:.2f} s, AUC {auc_s:.4f}, "
            f"{sp.optimizer_result_.get('n_eval')} evaluations")
        rows.append({"n": n, "dense_points": int(len(sub)), "dense_s": t_d, "dense_auc": auc_d,
                     "sparse_points": n, "inducing": int(len(sp.Z_)), "sparse_s": t_s, "sparse_auc": auc_s,
                     "n_eval": sp.optimizer_result_.get("n_eval")})
    lines = ["| n | dense: points | dense: s | dense: AUC | sparse: points (m) | sparse: s | sparse: AUC | "
             "AUC sparse - dense |", "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['n']:,} | {r['dense_points']:,} | {r['dense_s']:.2f} | {r['dense_auc']:.4f} | "
                     f"{r['sparse_points']:,} ({r['inducing']}) | {r['sparse_s']:.2f} | {r['sparse_auc']:.4f} | "
                     f"{r['sparse_auc'] - r['dense_auc']:+.4f} |")
    big = max(rows, key=lambda r: r["n"])
    ok = big["sparse_s"] < TARGET_S and big["sparse_auc"] >= big["dense_auc"]
    lines += ["", f"target: n = {big['n']:,} in < {TARGET_S:g} s with AUC >= dense on 1,000: "
              f"{big['sparse_s']:.1f} s, AUC {big['sparse_auc']:.4f} vs {big['dense_auc']:.4f}: "
              + ("met" if ok else "NOT met")]
    print("\n".join(lines))
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "target_met": ok}, indent=2) + "\n")
    return 0
