"""``blepos bench handlers``: what each service's handler costs per scan, in one process, without Zenoh.

The soak's workload (1,000 phones, 2,000 scans/s of data time, 6-12 beacons a scan) goes through the
three handlers in batches of ``--batch`` scans: ingest decodes the scans and publishes obs, the
classifier annotates them, the localizer filters the los (and the obs twins too, for a localizer that
subscribes to obs/** all the time, as blepos did before 0.2). Each stage's time includes encoding
its outputs as a live service publishes them (:func:`blepos.runtime.bundles.plan_puts`: the obs and los of a
call in bundles), and the next stage takes the bundles apart, as its runtime does. Rounds of
``--scans`` scans follow one another on the same handlers (the first is warm-up and not reported).

``--against DIR`` measures a second checkout (a ``git worktree`` of another revision) the same way,
interleaved with this one (A, B, A, B, ...), and prints the ratios side by side: on a shared VM
whose speed changes from one minute to the next, only measurements taken in the same minutes
compare. Each measurement runs in a fresh subprocess whose ``blepos`` is the tree measured.

This module imports nothing of blepos at the top: the worker sets up the tree first.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

STAGES = ("ingest", "classifier", "localizer")


def _use_tree(tree: Path) -> None:
    """Make ``blepos`` and ``blepos.services`` resolve to ``tree``'s shared/ and services/."""
    import importlib.util

    sys.path.insert(0, str(tree / "shared"))
    import blepos

    if not Path(blepos.__file__).resolve().is_relative_to(tree.resolve()):
        raise SystemExit(f"blepos bench handlers: {tree} has no shared/blepos to import")
    spec = importlib.util.spec_from_file_location("blepos.services", tree / "services" / "__init__.py",
                                                  submodule_search_locations=[str(tree / "services")])
    mod = importlib.util.module_from_spec(spec)
    sys.modules["blepos.services"] = mod
    spec.loader.exec_module(mod)


def stage_costs(batch: int, rounds: int, n_scans: int, seed: int = 0,
                warmup_scans: int | None = None) -> list[dict[str, float]]:
    """us per scan of each stage, one dict per measured round of ``n_scans`` scans, after a warm-up
    round of ``warmup_scans`` (default ``n_scans``) that is not reported. Imports the blepos in use."""
    import time

    import numpy as np

    from blepos.wire import codec
    from blepos.tools.bench.pipeline import Phones, bench_site, scan_payload
    from blepos.runtime.messages import Incoming
    from blepos.tools.demo import bundled
    from blepos.wire.keys import Keys
    from blepos.engine.model import LosModel
    from blepos.runtime.classifier import ClassifierHandler, ClassifierSettings
    from blepos.runtime.ingest import IngestHandler, IngestSettings
    from blepos.runtime.localizer import LocalizerHandler, LocalizerSettings

    site = bench_site()
    keys, ids = Keys(site.site_id), site.anchor_ids()
    n_phones = 1000
    phones = Phones(site, n_phones, np.random.default_rng(seed))
    stages = {"ingest": IngestHandler(site, keys, IngestSettings(max_future_s=None)),
              "classifier": ClassifierHandler(LosModel.load(bundled("model")), site, keys, ClassifierSettings()),
              "localizer": LocalizerHandler(site, keys, LocalizerSettings(seed=seed, spec="PFG-C"))}
    # a localizer that asks for its subscriptions gets the obs only when it wants them (never here)
    obs_twins = not hasattr(stages["localizer"], "wanted_subscriptions")
    try:
        from blepos.runtime.bundles import plan_puts
        from blepos.runtime.settings import BusSettings

        bundle_max = BusSettings().bundle_max
    except ImportError:
        plan_puts = None
    obs_head, los_head = f"{keys.base}/obs/", f"{keys.base}/los/"
    t0, out, first = 1.8e9, [], 0  # first: the index of the round's first scan in the whole stream
    for rnd, size in enumerate([n_scans if warmup_scans is None else warmup_scans] + [n_scans] * rounds):
        stream = first + np.arange(size)
        first += size
        idx = stream % n_phones
        t_rel = stream / 2000.0
        _, order, rssi, k = phones.scans(idx, t_rel)
        scans = [Incoming(keys.scan(f"phone{i:04d}"),
                          scan_payload(f"phone{i:04d}", float(t0 + t_rel[j]), int(stream[j]) // n_phones,
                                       site.site_id, [ids[b] for b in order[j][:k[j]]], rssi[j][:k[j]].tolist()),
                          codec.ENCODING_MSGPACK, t0 + t_rel[j]) for j, i in enumerate(idx)]
        spent = dict.fromkeys(stages, 0.0)
        for j in range(0, size, batch):
            now = t0 + t_rel[j]
            inputs = {"ingest": scans[j:j + batch]}
            for name, h in stages.items():
                a = time.perf_counter()
                res = h.handle(inputs[name], now) + h.tick(now)
                if plan_puts is None:  # a tree from before bundles: one put a message
                    puts = [(o.key, o.message, 1) for o in res]
                else:
                    puts = plan_puts(res, keys, name, bundle_max)
                wired = [Incoming(k, p if isinstance(p, bytes) else codec.encode(p), codec.ENCODING_MSGPACK, now)
                         for k, p, _ in puts]
                spent[name] += time.perf_counter() - a
                data = [w for w in wired if w.key.startswith((obs_head, los_head))]
                if name == "ingest":
                    inputs["classifier"] = data
                elif name == "classifier":
                    inputs["localizer"] = (inputs["classifier"] if obs_twins else []) + data
        if rnd:
            out.append({name: v / size * 1e6 for name, v in spent.items()})
    return out


def handler_costs(n_scans: int = 4000, batch: int = 10, seed: int = 0) -> dict[str, float]:
    """Cost of each service's handler without Zenoh, us per scan, on the soak's workload, in this
    process (:func:`stage_costs`: ingest -> classifier -> localizer in batches of ``batch`` scans,
    outputs encoded; the first quarter is warm-up). Measured next to a live run (``blepos bench
    soak``), this tells a slow machine from a slow pipeline."""
    (row,) = stage_costs(batch, rounds=1, n_scans=n_scans - n_scans // 4, seed=seed, warmup_scans=n_scans // 4)
    return {name: round(v, 1) for name, v in row.items()}


def _run(tree: Path | None, batch: int, rounds: int, n_scans: int) -> list[dict[str, float]]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--batch", str(batch),
           "--rounds", str(rounds), "--scans", str(n_scans)]
    if tree is not None:
        cmd += ["--tree", str(tree)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"blepos bench handlers: the measurement of {tree or 'this tree'} failed:\n"
                         f"{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _summary(rows: list[dict[str, float]]) -> dict[str, tuple[float, float]]:
    cols = {s: [r[s] for r in rows] for s in STAGES}
    cols["total"] = [sum(r[s] for s in STAGES) for r in rows]
    return {k: (min(v), statistics.median(v)) for k, v in cols.items()}


def _this_tree() -> Path | None:
    """The checkout this module runs from, if it is one (shared/blepos and services/ side by side)."""
    root = Path(__file__).resolve().parents[3]
    return root if (root / "services" / "__init__.py").exists() and (root / "shared" / "blepos").is_dir() else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="blepos bench handlers", description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, action="append", help="scans per handle call; repeatable (default 10, 256)")
    p.add_argument("--rounds", type=int, default=3, help="measured rounds per run (after one warm-up round)")
    p.add_argument("--scans", type=int, default=3000, help="scans per round")
    p.add_argument("--repeat", type=int, default=2, help="runs per tree, interleaved with the other tree's")
    p.add_argument("--against", type=Path, help="another checkout to compare with (e.g. a git worktree)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--tree", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    batches = args.batch or [10, 256]
    if args.worker:
        here = str(Path(__file__).resolve().parent)
        sys.path[:] = [x for x in sys.path if x != here]  # run by path: its folder is no package root
        if args.tree is not None:
            _use_tree(args.tree)
        print(json.dumps(stage_costs(batches[0], args.rounds, args.scans)))
        return 0
    trees = {"this": _this_tree()}
    if args.against is not None:
        if not (args.against / "shared" / "blepos").is_dir():
            print(f"blepos bench handlers: {args.against} is not a blepos checkout (no shared/blepos)",
                  file=sys.stderr)
            return 2
        trees["against"] = args.against
    print(f"blepos bench handlers: us per scan (min / median over {args.repeat} x {args.rounds} rounds of "
          f"{args.scans} scans), trees: " + ", ".join(f"{k} = {v or 'installed package'}" for k, v in trees.items()))
    for batch in batches:
        rows = {k: [] for k in trees}
        for _ in range(args.repeat):
            for name, tree in trees.items():
                print(f"  batch {batch}: measuring {name} ...", file=sys.stderr, flush=True)
                rows[name] += _run(tree, batch, args.rounds, args.scans)
        s = {k: _summary(v) for k, v in rows.items()}
        print(f"\n| batch {batch} | " + " | ".join(trees) + (" | this / against (min, median) |" if len(trees) > 1
                                                          else " |"))
        print("|---|" + "---:|" * (len(trees) + (len(trees) > 1)))
        for col in (*STAGES, "total"):
            cells = [f"{s[k][col][0]:.1f} / {s[k][col][1]:.1f}" for k in trees]
            if len(trees) > 1:
                (a0, a1), (b0, b1) = s["this"][col], s["against"][col]
                cells.append(f"{a0 / b0:.2f}, {a1 / b1:.2f}")
            print(f"| {col} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
