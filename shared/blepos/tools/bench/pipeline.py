"""`blepos bench pipeline`: the whole live system under a paced scan load.

Router + ingest + classifier + localizer as real processes on this machine
(fresh ones for every offered rate), a publisher in its own process (its own
Zenoh session) playing T phones in a synthetic **receiver-mode** site, and a
pose subscriber in this process. Each spec of ``--spec`` is measured in turn:
by default the engine's default spec first (what a user's localizer runs
without a model, with its own particle count), then PFG-C (the paper's filter
with the bundled classifier, 100 particles). For each offered rate R:

1. warm-up: one scan per phone (creates every filter and every key's route),
   not counted;
2. run: R scans/s for ``--seconds``, paced on ``perf_counter`` in ticks of ``--tick-ms``
   (each tick publishes the scans due by then), each scan one phone hearing
   6-10 beacons, RSSI from the site's path-loss model (Table I) plus
   N(0, sigma_db^2), rounded to whole dBm, ``t_s`` = wall clock at publish;
3. drain: wait until every scan has its pose (or poses stop coming).

With ingest's window 0 (receiver mode) and ``--reorder-s 0`` each scan becomes
one obs, one los and one pose carrying the scan's ``t_s``, so a pose is
matched to its scan by (target, t_s) and scan-to-pose latency is the pose's
arrival wall time minus ``t_s`` (one clock: everything runs on this machine).

A rate is *sustained* when every scan produced a pose (a classified one when the
spec uses the classifier; the obs/los column then counts the obs the
localizer of a plain spec did not get), no service
overflowed or rejected anything, the publisher kept the offered rate, and the
backlog drained within ``--max-drain-s`` of the last publish. Stage counts
(obs, los) and overflow counters come from the services' own counters, which
they log when they stop.

The machine is usually shared: each row records the 1-minute load average at
its start and the CPU each process used during the run.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import platform
import signal
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from blepos.core.geometry import anchor_distances

TARGET_RATE = 3000.0  # scans/s sustained with no loss, the default spec (issue 28)
TARGET_P99_MS = 25.0  # p99 scan-to-pose latency at 1,000 scans/s, the default spec (issue 28)
SERVICES = ("ingest", "classifier", "localizer")

# 10 beacons at 2.5 m on a 20 x 20 m floor: the corners, the edge midpoints and two inside
BEACONS_XY_M = ((1.0, 1.0), (10.0, 0.5), (19.0, 1.0), (0.5, 10.0), (19.5, 10.0),
                (1.0, 19.0), (10.0, 19.5), (19.0, 19.0), (7.0, 8.0), (13.0, 12.0))
BEACON_Z_M = 2.5
FLOOR_M = 20.0


def bench_site():
    """The synthetic receiver-mode site: BEACONS_XY_M on a FLOOR_M square, no walls,
    Table I path loss."""
    from blepos.wire.site import Anchor, Bounds, Site

    return Site(
        site_id="bench", name="blepos bench pipeline (synthetic)", mode="receiver",
        anchors=tuple(Anchor(id=f"b{i:02d}", x_m=x, y_m=y, z_m=BEACON_Z_M) for i, (x, y) in enumerate(BEACONS_XY_M)),
        bounds=Bounds(xmin_m=0.0, xmax_m=FLOOR_M, ymin_m=0.0, ymax_m=FLOOR_M),
        receiver_height_m=1.0,
    )


# --------------------------------------------------------------------------- phones


class Phones:
    """T phones on Lissajous paths (about 1 m/s) hearing the site's beacons.

    ``scans(idx, t_rel_s)`` gives, for phones idx (M,) at times t_rel_s (M,)
    after the start: true (x, y) (M, 2), heard beacon indices and RSSI (M, A)
    with the first ``k`` (M,) entries valid (6-10 strongest by noisy RSSI).
    """

    def __init__(self, site, n_phones: int, rng: np.random.Generator):
        self.anchors = site.anchor_positions()
        self.pathloss = site.pathloss
        self.z_m = site.receiver_height_m
        self.rng = rng
        self.centre = rng.uniform(8.0, 12.0, (n_phones, 2))
        self.amp = rng.uniform(3.0, 6.0, (n_phones, 2))
        self.w = rng.uniform(0.1, 0.2, (n_phones, 2))  # rad/s: peak speed amp * w, about 1 m/s
        self.phase = rng.uniform(0.0, 2 * np.pi, (n_phones, 2))

    def position(self, idx: np.ndarray, t_rel_s: np.ndarray) -> np.ndarray:
        return self.centre[idx] + self.amp[idx] * np.sin(self.w[idx] * t_rel_s[:, None] + self.phase[idx])

    def scans(self, idx: np.ndarray, t_rel_s: np.ndarray):
        xy = self.position(idx, t_rel_s)
        d = anchor_distances(xy[:, :1], xy[:, 1:], self.z_m, self.anchors)
        rssi = self.pathloss.mean_dbm(d) + self.rng.normal(0.0, self.pathloss.sigma_db, d.shape)
        rssi = np.clip(np.round(rssi), -127.0, 20.0)
        order = np.argsort(-rssi, axis=1)
        k = self.rng.integers(6, min(10, self.anchors.shape[0]) + 1, len(idx))
        return xy, order, np.take_along_axis(rssi, order, axis=1), k


# --------------------------------------------------------------------------- publisher process


def scan_payload(source_id: str, t_s: float, seq: int, site_id: str, anchor_ids: list[str],
                 rssi_dbm: list[float]) -> bytes:
    """A receiver scan as msgpack, byte for byte what ``codec.encode(ScanReport(...))`` writes, without
    building the models: the phones share the machine with the system under test, and real phones
    would not (tests/test_bench_soak.py checks the bytes)."""
    import msgpack

    return msgpack.packb({"schema_version": 1, "source_id": source_id, "kind": "receiver", "t_s": t_s, "seq": seq,
                          "readings": [{"id": a, "rssi_dbm": float(r)} for a, r in zip(anchor_ids, rssi_dbm)],
                          "site_id": site_id}, use_bin_type=True)


class ScanBytes:
    """:func:`scan_payload`'s bytes for one phone, in two parts: what comes before ``t_s`` is fixed per
    phone, what comes after ``seq`` (the readings and the site) is packed before the run, so a scan
    costs the phones only the time and the seq spliced in between when it is published."""

    def __init__(self, source_id: str, site_id: str) -> None:
        import msgpack

        self._pack = msgpack.Packer(use_bin_type=True).pack
        self.site_id = site_id
        p = self._pack
        # a map of 7 entries, in codec.encode's order: schema_version, source_id, kind, t_s, seq, readings, site_id
        self.head = b"\x87" + p("schema_version") + p(1) + p("source_id") + p(source_id) + p("kind") + p("receiver") \
            + p("t_s") + b"\xcb"

    def tail(self, anchor_ids: list[str], rssi_dbm: list[float]) -> bytes:
        p = self._pack
        return (p("readings") + p([{"id": a, "rssi_dbm": float(r)} for a, r in zip(anchor_ids, rssi_dbm)])
                + p("site_id") + p(self.site_id))

    def payload(self, t_s: float, seq: int, tail: bytes) -> bytes:
        return b"".join((self.head, _F64(float(t_s)), b"\xa3seq", self._pack(seq), tail))


_F64 = struct.Struct(">d").pack  # msgpack's float 64 (after its 0xcb)


TICK_MS = 10.0
"""The phones' pacing: every tick publishes the scans due by then, each stamped when it is put.

The phones' process is test equipment sharing the machine with the system it measures: ticks of
10 ms (20 scans at 2,000 scans/s, the bursts a BLE gateway forwards) cost it and the router less
CPU per scan than ticks of 1 ms. Latency is measured from each scan's own put, so a tick adds no
latency to the figures."""


def add_tick_argument(p) -> None:
    p.add_argument("--tick-ms", type=float, default=TICK_MS,
                   help="the phones publish the scans due every this many ms, in one burst (a gateway's "
                        "forwarding; 1 ms: nearly one scan at a time)")


def _publisher(endpoint: str, site_path: str, rate: float, seconds: float, n_phones: int, warm_rate: float,
               seed: int, out_path: str, ready, go_warm, warm_done, go_run, run_done, may_exit,
               tick_s: float = TICK_MS / 1e3) -> None:
    """The phones: a spawned process with its own Zenoh session (never forked with one).

    Paced on perf_counter in ticks of ``tick_s`` (:data:`TICK_MS`): each tick publishes every
    scan due by then, each stamped with the wall clock when it is published."""
    import zenoh

    from blepos.runtime.session import Publisher, zenoh_config
    from blepos.wire.keys import Keys
    from blepos.wire.site import load_site

    site = load_site(site_path)
    keys = Keys(site.site_id)
    ids = site.anchor_ids()
    rng = np.random.default_rng(seed)
    phones = Phones(site, n_phones, rng)
    names = [f"phone{i:04d}" for i in range(n_phones)]
    scan_keys = [keys.scan(n) for n in names]
    seq = np.zeros(n_phones, np.int64)
    n_run = int(round(rate * seconds))
    # round robin in a shuffled order: every phone scans every n_phones / rate s
    order = rng.permutation(n_phones)
    run_idx = order[np.arange(n_run) % n_phones]
    xy, beacon, rssi, k = phones.scans(run_idx, np.arange(n_run) / rate)

    scan_bytes = [ScanBytes(n, site.site_id) for n in names]
    # each scan's readings packed now: publishing then costs the phones (which share the machine with
    # the system they measure) the time and the seq alone
    run_list = run_idx.tolist()
    tails = [scan_bytes[i].tail([ids[b] for b in b_row[:kk]], r_row[:kk].tolist())
             for i, b_row, r_row, kk in zip(run_list, beacon, rssi, k.tolist())]

    with zenoh.open(zenoh_config("client", [endpoint])) as session:
        pub = Publisher(session)

        def put(i: int, tail: bytes) -> float:
            t_s = time.time()
            pub.put(scan_keys[i], scan_bytes[i].payload(t_s, int(seq[i]), tail))
            seq[i] += 1
            return t_s

        ready.set()
        go_warm.wait()
        # the warm-up also declares every key's publisher (Publisher declares on first put)
        _, wb, wr, wk = phones.scans(order, np.zeros(n_phones))
        t_warm = np.empty(n_phones)
        t0 = time.perf_counter()
        for j, i in enumerate(order):
            t_warm[j] = put(int(i), scan_bytes[i].tail([ids[b] for b in wb[j][:wk[j]]], wr[j][:wk[j]].tolist()))
            due = t0 + (j + 1) / warm_rate
            while (dt := due - time.perf_counter()) > 0:
                time.sleep(dt)
        warm_done.set()
        go_run.wait()

        t_pub = np.empty(n_run)
        lag_s = np.empty(n_run)
        cpu0 = time.process_time()
        t0 = time.perf_counter()
        j = 0
        while j < n_run:
            # every tick, publish what is due by now: scan j is due at t0 + j / rate
            now = time.perf_counter()
            due_n = min(n_run, int((now - t0) * rate) + 1)
            while j < due_n:
                lag_s[j] = time.perf_counter() - (t0 + j / rate)
                t_pub[j] = put(run_list[j], tails[j])
                j += 1
            if j < n_run:
                time.sleep(max(0.0, max(t0 + j / rate, now + tick_s) - time.perf_counter()))
        cpu_s = time.process_time() - cpu0
        np.savez(out_path, idx=run_idx, t_s=t_pub, xy=xy, lag_s=lag_s, cpu_s=cpu_s, warm_idx=order, warm_t_s=t_warm)
        run_done.set()
        # undeclaring 1,000 publishers makes the router rebuild its routes: not while the last scans drain
        may_exit.wait(600)
        pub.close()


# --------------------------------------------------------------------------- one rate


@dataclass
class RateResult:
    rate: float
    scans: int = 0
    achieved_rate: float = 0.0
    publish_lag_p99_ms: float = math.nan
    publish_lag_max_ms: float = math.nan
    poses: int = 0
    lost: int = 0
    warm_lost: int = 0
    unmatched_poses: int = 0
    unclassified: int = 0
    obs_lost: int = 0
    los_lost: int = 0
    overflow: int = 0
    rejected: int = 0
    error_reports: int = 0
    p50_ms: float = math.nan
    p99_ms: float = math.nan
    max_ms: float = math.nan
    drain_s: float = math.nan
    median_error_m: float = math.nan
    load_1min: float = math.nan
    cpu_pct: dict = field(default_factory=dict)
    cpu_us_per_scan: dict = field(default_factory=dict)
    handler_us_per_scan: dict = field(default_factory=dict)  # soak: handler_costs() before/after the run
    cpu_threads_us_per_scan: dict = field(default_factory=dict)
    stage_ms: dict = field(default_factory=dict)
    p99_by_second_ms: list = field(default_factory=list)
    counters: dict = field(default_factory=dict)
    exit_codes: dict = field(default_factory=dict)
    # process -> {"start", "end", "max", "series" (every second)}: resident memory, MB
    rss_mb: dict = field(default_factory=dict)
    sustained: bool = False
    why_not: str = ""
    log_dir: str = ""


def _cpu_s(pid: int) -> float:
    """utime + stime of a process, s (Linux /proc; nan elsewhere)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            parts = f.read().rsplit(")", 1)[1].split()
        return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.nan


def rss_mb(pid: int) -> float:
    """Resident set size of a process, MB (Linux /proc; nan elsewhere)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return math.nan


class RssSampler:
    """Samples the resident memory of some processes once a second in a thread (start, end, max)."""

    def __init__(self, pids: dict[str, int], every_s: float = 1.0):
        import threading

        self.pids, self.every_s = pids, every_s
        self.start = {n: rss_mb(p) for n, p in pids.items()}
        self.max = dict(self.start)
        self.series: dict[str, list[float]] = {n: [v] for n, v in self.start.items()}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            for n, p in self.pids.items():
                v = rss_mb(p)
                self.series[n].append(v)
                if v > self.max[n]:
                    self.max[n] = v

    def stop(self) -> dict:
        self._stop.set()
        self._thread.join(5)
        end = {n: rss_mb(p) for n, p in self.pids.items()}
        return {n: {"start": round(self.start[n], 1), "end": round(end[n], 1),
                    "max": round(max(self.max[n], end[n]), 1),
                    "series": [round(v, 1) for v in self.series[n] + [end[n]]]} for n in self.pids}


def _thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU per thread kind of a process, s: "main" (the worker), "python" (other Python threads:
    Zenoh's callback thread), and Zenoh's runtime pools by name ("rx", "tx", "app", ...)."""
    out: dict[str, float] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                name = f.read().strip()
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                parts = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        kind = "main" if int(tid) == pid else name.split("-")[0]
        out[kind] = out.get(kind, 0.0) + (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")
    return out


def _stop_counters(log_path: Path) -> dict:
    """The counters a service logs on stop (its JSON "service stopped" line)."""
    out: dict = {}
    try:
        for line in log_path.read_text(errors="replace").splitlines():
            if line.startswith("{") and '"event": "stop"' in line:
                out = json.loads(line)
    except (OSError, ValueError):
        pass
    return out


def run_rate(rate: float, args, site_path: Path, model_path: Path, log_root: Path, say) -> RateResult:
    import zenoh

    from blepos.wire import codec
    from blepos.runtime.bundles import sample_items
    from blepos.runtime.session import zenoh_config
    from blepos.tools.demo import Collector, Processes, free_port, wait_alive
    from blepos.wire.keys import Keys
    from blepos.wire.schemas import UNCLASSIFIED, LosObservations, Observations, PoseEstimate

    res = RateResult(rate=rate, load_1min=os.getloadavg()[0])
    keys = Keys("bench")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log_dir = Path(tempfile.mkdtemp(prefix=f"rate{int(rate)}-", dir=log_root))
    res.log_dir = str(log_dir)
    procs = Processes(log_dir)
    common = ["--site", str(site_path), "--connect", endpoint, "--log-format", "json", "--stats-interval-s", "0"]
    procs.start("router", ["router", "--listen", endpoint, "--log-format", "json"])
    procs.start("ingest", ["ingest", *common, "--reorder-s", str(args.reorder_s)])
    procs.start("classifier", ["classifier", *common, "--model", str(model_path)])
    procs.start("localizer", ["localizer", *common, "--seed", str(args.seed), "--spec", args.spec])

    # the subscriber only appends (arrival wall time, payload); decoding waits for the end
    raw: list[tuple[float, bytes]] = []
    raw_obs: list[tuple[float, str, bytes]] = []  # (arrival, key, payload): a bundle is taken apart at the end
    raw_los: list[tuple[float, str, bytes]] = []
    col = Collector()
    ctx = mp.get_context("spawn")
    ev = [ctx.Event() for _ in range(6)]
    out_path = log_dir / "published.npz"
    publisher = ctx.Process(target=_publisher, args=(endpoint, str(site_path), rate, args.seconds, args.targets,
                                                     min(rate, args.warm_rate), args.seed, str(out_path), *ev,
                                                     args.tick_ms / 1e3))
    try:
        with zenoh.open(zenoh_config("client", [endpoint])) as session:
            subs = [session.declare_subscriber(keys.pose_all(),
                                               lambda s: raw.append((time.time(), s.payload.to_bytes()))),
                    session.declare_subscriber(keys.errors_all(), col.on_error)]
            if args.stages:  # diagnosis: two more streams (los ~9 kB each) through the router to us
                subs += [session.declare_subscriber(
                             keys.obs_all(), lambda s: raw_obs.append((time.time(), str(s.key_expr), s.payload.to_bytes()))),
                         session.declare_subscriber(
                             keys.los_all(), lambda s: raw_los.append((time.time(), str(s.key_expr), s.payload.to_bytes())))]
            wait_alive(session, keys, SERVICES, procs)
            publisher.start()
            ready, go_warm, warm_done, go_run, run_done, may_exit = ev
            # the phones pack every scan before they are ready (~30,000 a second here; 10,000 allowed)
            if not ready.wait(60 + rate * args.seconds / 10_000):
                raise RuntimeError("publisher did not start")
            go_warm.set()
            if not warm_done.wait(120):
                raise RuntimeError("publisher warm-up did not finish")
            # every warm-up pose in (a missing one is reported as lost below, not waited for forever)
            _wait(lambda: len(raw) >= args.targets, 30.0, procs, fail=False)
            pids = {**{n: p.pid for n, p in procs.procs.items()}, "publisher": publisher.pid}
            cpu0 = {n: _cpu_s(p) for n, p in pids.items()}
            threads0 = {n: _thread_cpu_s(p) for n, p in pids.items() if n != "publisher"}
            rss = RssSampler({n: p.pid for n, p in procs.procs.items()})
            t_go = time.monotonic()
            bench_cpu0 = time.process_time()
            go_run.set()
            while not run_done.wait(1.0):
                if not publisher.is_alive():
                    raise RuntimeError(f"publisher exited with {publisher.exitcode}")
            with np.load(out_path) as z:  # read each array once: an NpzFile re-reads one at every access
                pub = {k: z[k] for k in z.files}
            n_run = len(pub["t_s"])
            t_end_wall = float(pub["t_s"][-1])
            # drain: every pose in, or nothing new for drain_timeout_s
            last_n, last_change = -1, time.monotonic()
            while len(raw) < args.targets + n_run and time.monotonic() - last_change < args.drain_timeout_s:
                procs.check()
                time.sleep(0.05)
                if len(raw) != last_n:
                    last_n, last_change = len(raw), time.monotonic()
            wall = time.monotonic() - t_go
            res.rss_mb = rss.stop()
            cpu = {n: _cpu_s(p) for n, p in pids.items() if n != "publisher"}
            threads1 = {n: _thread_cpu_s(p) for n, p in pids.items() if n != "publisher"}
            res.cpu_threads_us_per_scan = {
                n: {k: round((v - threads0[n].get(k, 0.0)) / n_run * 1e6) for k, v in sorted(t.items())}
                for n, t in threads1.items()}
            res.cpu_pct = {n: round(100 * (cpu[n] - cpu0[n]) / wall, 1) for n in cpu}
            res.cpu_us_per_scan = {n: round((cpu[n] - cpu0[n]) / n_run * 1e6) for n in cpu}
            res.cpu_us_per_scan["publisher"] = round(float(pub["cpu_s"]) / n_run * 1e6)
            res.cpu_us_per_scan["bench"] = round((time.process_time() - bench_cpu0) / n_run * 1e6)
            for s in subs:
                s.undeclare()
            may_exit.set()
            publisher.join(30)
    finally:
        res.exit_codes = _stop_in_order(procs)
        ev[5].set()  # may_exit
        if publisher.is_alive():
            publisher.join(10)
        if publisher.is_alive():
            publisher.terminate()
    res.scans = n_run
    res.achieved_rate = (n_run - 1) / (pub["t_s"][-1] - pub["t_s"][0]) if n_run > 1 else 0.0
    lag_ms = pub["lag_s"] * 1e3
    res.publish_lag_p99_ms, res.publish_lag_max_ms = float(np.percentile(lag_ms, 99)), float(lag_ms.max())

    names = [f"phone{i:04d}" for i in range(args.targets)]
    want = {(names[i], t): j for j, (i, t) in enumerate(zip(pub["idx"].tolist(), pub["t_s"].tolist()))}
    warm = {(names[i], t) for i, t in zip(pub["warm_idx"].tolist(), pub["warm_t_s"].tolist())}
    lat_ms, err_m, arrival, loc_ms = [], [], [], []
    seen, warm_seen = set(), set()
    for wall_s, payload in raw:
        p = codec.decode(PoseEstimate, payload)
        key = (p.target_id, p.t_s)
        j = want.get(key)
        if j is None:
            if key in warm:
                warm_seen.add(key)
            else:
                res.unmatched_poses += 1
            continue
        if j in seen:
            continue
        seen.add(j)
        res.unclassified += p.classifier_version == UNCLASSIFIED
        lat_ms.append((wall_s - p.t_s) * 1e3)
        if p.latency_ms is not None:
            loc_ms.append(p.latency_ms)
        arrival.append(wall_s)
        err_m.append(math.hypot(p.x_m - pub["xy"][j, 0], p.y_m - pub["xy"][j, 1]))
    res.poses = len(seen)
    res.lost = n_run - res.poses
    res.warm_lost = len(warm) - len(warm_seen)
    if lat_ms:
        lat = np.asarray(lat_ms)
        res.p50_ms, res.p99_ms, res.max_ms = (float(np.percentile(lat, 50)), float(np.percentile(lat, 99)),
                                              float(lat.max()))
        res.drain_s = max(0.0, max(arrival) - t_end_wall)
        # per second of the run: a single stall shows up as one bad second, a backlog as a ramp
        t_scan = np.asarray(arrival) - lat / 1e3
        sec = np.floor(t_scan - float(pub["t_s"][0])).astype(int)
        order = np.argsort(sec, kind="stable")
        _, first = np.unique(sec[order], return_index=True)
        res.p99_by_second_ms = [round(float(np.percentile(g, 99)), 1) for g in np.split(lat[order], first[1:])]
        res.median_error_m = float(np.median(err_m))
    if loc_ms:  # PoseEstimate.latency_ms: los received -> its batch starts (the filter's time is not in it)
        res.stage_ms["localizer_wait"] = {"p50": float(np.percentile(loc_ms, 50)),
                                          "p99": float(np.percentile(loc_ms, 99))}
    if args.stages:
        t_pub = {(names[i], t): t for i, t in zip(pub["idx"].tolist(), pub["t_s"].tolist())}
        for name, tp, items in (("obs", Observations, raw_obs), ("los", LosObservations, raw_los)):
            lat = [(w - m.t_s) * 1e3 for w, k, sample in items for _, b in sample_items(k, sample)
                   for m in (codec.decode(tp, b),) if (m.target_id, m.t_s) in t_pub]
            if lat:
                res.stage_ms[name] = {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99))}
        res.stage_ms["pose"] = {"p50": res.p50_ms, "p99": res.p99_ms}
    c = {n: _stop_counters(log_dir / f"{n}.log") for n in SERVICES}
    res.counters = {n: {k: v for k, v in d.items() if isinstance(v, (int, float)) and k != "t"} for n, d in c.items()}
    ing, cls, loc = (res.counters.get(n, {}) for n in SERVICES)
    res.obs_lost = ing.get("obs_published", 0) - cls.get("obs_received", 0)
    from blepos.engine import parse_spec

    plain = not parse_spec(args.spec).uses_classifier  # its localizer takes the obs, not the los
    res.los_lost = (ing.get("obs_published", 0) - loc.get("obs_received", 0) if plain
                    else cls.get("los_published", 0) - loc.get("los_received", 0))
    res.overflow = sum(d.get("queue_overflow", 0) for d in res.counters.values())
    res.rejected = (ing.get("scans_rejected", 0) + ing.get("readings_rejected", 0) + cls.get("rejected", 0)
                    + loc.get("rejected", 0))
    res.error_reports = len(col.errors)
    why = []
    if res.lost or res.unmatched_poses:
        why.append(f"{res.lost} scans without pose")
    if res.warm_lost:
        why.append(f"{res.warm_lost} warm-up scans without pose")
    if res.unclassified and not plain:
        why.append(f"{res.unclassified} poses unclassified (los later than the 0.5 s fallback)")
    if res.overflow:
        why.append(f"{res.overflow} queue overflows")
    if res.rejected or res.error_reports:
        why.append(f"{res.rejected} rejected")
    if res.achieved_rate < 0.99 * rate:
        why.append(f"publisher reached only {res.achieved_rate:.0f}/s")
    if not res.drain_s <= args.max_drain_s:
        why.append(f"drain {res.drain_s:.2f} s > {args.max_drain_s:g} s")
    if any(v != 0 for v in res.exit_codes.values()):
        why.append(f"exit codes {res.exit_codes}")
    res.sustained = not why
    res.why_not = "; ".join(why)
    say(f"[pipeline] {rate:>7.0f}/s: {'sustained' if res.sustained else 'NOT sustained'}; "
        f"{res.poses}/{res.scans} poses, p50 {res.p50_ms:.1f} ms, p99 {res.p99_ms:.1f} ms, "
        f"drain {res.drain_s:.2f} s, load {res.load_1min:.2f}, CPU us/scan {res.cpu_us_per_scan}"
        + (f" ({res.why_not})" if why else "") + (f"; stages {res.stage_ms}" if res.stage_ms else "")
        + f"; p99 per second {res.p99_by_second_ms}")
    return res


def _stop_in_order(procs, gap_s: float = 0.3) -> dict:
    """SIGTERM the services upstream first, so each one's last output reaches the next before it stops."""
    for name in SERVICES:
        p = procs.procs.get(name)
        if p is not None and p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
            time.sleep(gap_s)
    return procs.stop()


def _wait(cond, timeout_s: float, procs, fail: bool = True) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        procs.check()
        if time.monotonic() > deadline:
            if fail:
                raise RuntimeError(f"timed out after {timeout_s} s")
            return False
        time.sleep(0.05)
    return True


# --------------------------------------------------------------------------- search and report


def search_rates(measure, fixed: list[float], start: float, step: float, resolution: float,
                 max_rate: float) -> list[RateResult]:
    """Measure the fixed rates, then go up by ``step`` from ``start`` until a rate fails,
    then bisect between the best sustained and the lowest failed rate to ``resolution``."""
    done: dict[float, RateResult] = {}

    def at(r: float) -> RateResult:
        if r not in done:
            done[r] = measure(r)
        return done[r]

    for r in fixed:
        at(r)
    if start > 0:
        r = start
        while r <= max_rate and at(r).sustained:
            r += step
        while True:
            ok = [x for x, v in done.items() if v.sustained]
            best = max(ok, default=0.0)
            bad = min((x for x, v in done.items() if not v.sustained and x > best), default=None)
            if bad is None or bad - best <= resolution:
                break
            at(round((best + bad) / 2 / resolution) * resolution if (bad - best) > 2 * resolution
               else best + resolution)
    return [done[r] for r in sorted(done)]


def spec_label(spec: str) -> str:
    """The spec with the particle count its localizer runs here (no model: the spec's own)."""
    from blepos.core import pf
    from blepos.engine import DEFAULT_PARTICLES, parse_spec

    tuned = parse_spec(spec).tuned
    return f"{spec} with {DEFAULT_PARTICLES if tuned else pf.FilterConfig().n_particles} particles"


def max_sustained(rows: list[RateResult]) -> float:
    """Highest sustained rate below the first failing one (a lucky pass above a failure does not count)."""
    best = 0.0
    for r in sorted(rows, key=lambda r: r.rate):
        if not r.sustained:
            break
        best = r.rate
    return best


def format_table(rows: list[RateResult], meta: dict) -> str:
    head = ("| offered /s | achieved /s | scans | poses | lost | obs/los lost | unclassified | overflow | "
            "p50 ms | p99 ms | max ms | drain s | load | sustained |")
    lines = [head, "|" + "---|" * 14]
    for r in rows:
        lines.append(
            f"| {r.rate:,.0f} | {r.achieved_rate:,.0f} | {r.scans:,} | {r.poses:,} | {r.lost:,} | "
            f"{r.obs_lost}/{r.los_lost} | {r.unclassified:,} | {r.overflow} | {r.p50_ms:.1f} | {r.p99_ms:.1f} | "
            f"{r.max_ms:.1f} | {r.drain_s:.2f} | {r.load_1min:.2f} | {'yes' if r.sustained else 'no'} |")
    best = max_sustained(rows)
    at_1000 = next((r for r in rows if r.rate == 1000), None)
    at_best = next((r for r in rows if r.rate == best), None)
    lines.append("")
    lines.append(f"max sustained zero-loss rate: {best:,.0f} scans/s "
                 f"(target >= {TARGET_RATE:,.0f}: {'met' if best >= TARGET_RATE else 'NOT met'})"
                 + (f"; at it p50 {at_best.p50_ms:.1f} ms, p99 {at_best.p99_ms:.1f} ms" if at_best else ""))
    if at_1000 is not None:
        ok = at_1000.sustained and at_1000.p99_ms < TARGET_P99_MS
        lines.append(f"p99 scan-to-pose latency at 1,000 scans/s: {at_1000.p99_ms:.1f} ms "
                     f"(target < {TARGET_P99_MS:.0f} ms: {'met' if ok else 'NOT met'})")
    lines.append(f"setup: {meta['targets']} phones publishing every {meta.get('tick_ms', TICK_MS):g} ms, "
                 f"{meta['seconds']:g} s per rate, ingest reorder_s "
                 f"{meta['reorder_s']:g}, {meta['spec']}, {meta['cpus']} CPUs, "
                 f"load average at start {meta['load_start']}")
    fails = [r for r in rows if not r.sustained]
    for r in fails:
        lines.append(f"  {r.rate:,.0f}/s not sustained: {r.why_not}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="blepos bench pipeline",
        description="Router + ingest + classifier + localizer + a publisher on this machine: the highest "
                    "sustained scan rate with zero loss, and scan-to-pose latency p50/p99 at each rate.",
    )
    p.add_argument("--seconds", type=float, default=10.0, help="run length per rate, s")
    p.add_argument("--targets", type=int, default=1000, help="phones (targets), scanning round robin")
    p.add_argument("--rates", default="100,1000", help="comma-separated rates always measured, scans/s")
    p.add_argument("--search-from", type=float, default=2000.0, help="then go up from this rate (0: no search)")
    p.add_argument("--search-step", type=float, default=1000.0, help="step of the upward search, scans/s")
    p.add_argument("--resolution", type=float, default=250.0, help="bisection resolution, scans/s")
    p.add_argument("--max-rate", type=float, default=20000.0, help="stop the upward search here, scans/s")
    p.add_argument("--max-drain-s", type=float, default=1.0,
                   help="a sustained rate drains its backlog within this long after the last publish, s")
    p.add_argument("--drain-timeout-s", type=float, default=10.0, help="give up waiting when no pose came this long")
    p.add_argument("--reorder-s", type=float, default=0.0,
                   help="ingest re-order hold, s (its default 0.1 adds 100 ms to every scan by design)")
    p.add_argument("--spec", default=None,
                   help="the localizer's filter specs, comma-separated, each measured in turn (default: the "
                        "engine's default spec, then PFG-C)")
    p.add_argument("--warm-rate", type=float, default=1000.0, help="warm-up rate (one scan per phone), scans/s")
    p.add_argument("--seed", type=int, default=0)
    add_tick_argument(p)
    p.add_argument("--stages", action="store_true",
                   help="also time scan->obs and scan->los (subscribes to obs and los: more load on the router)")
    p.add_argument("--json", type=Path, help="write the rows and the setup to this file")
    p.add_argument("--keep-logs", action="store_true", help="keep the service logs (path printed)")
    args = p.parse_args(argv)

    from blepos.engine import Geometry, default_spec, parse_spec
    from blepos.tools.demo import bundled
    from blepos.wire.site import save_site

    default = default_spec(Geometry.of_site(bench_site()))  # what a localizer without a model runs there
    specs = [parse_spec(x).name for x in (args.spec or f"{default},PFG-C").split(",") if x.strip()]

    def say(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    log_root = Path(tempfile.mkdtemp(prefix="blepos-bench-pipeline-"))
    site_path = log_root / "site.json"
    save_site(bench_site(), site_path)
    model_path = bundled("model")
    meta = {
        "targets": args.targets, "seconds": args.seconds, "reorder_s": args.reorder_s, "specs": specs,
        "tick_ms": args.tick_ms, "cpus": os.cpu_count(), "load_start": " ".join(f"{x:.2f}" for x in os.getloadavg()),
        "python": platform.python_version(), "site": "10 beacons, 20 x 20 m, receiver mode",
        "model": str(model_path), "log_dir": str(log_root),
    }
    try:
        meta["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                        cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        pass
    say(f"[pipeline] {args.targets} phones, {args.seconds:g} s per rate; logs in {log_root}; "
        f"load average {meta['load_start']}")
    fixed = [float(x) for x in args.rates.split(",") if x.strip()]
    runs = []
    for spec in specs:
        spec_args = argparse.Namespace(**{**vars(args), "spec": spec})
        say(f"[pipeline] spec {spec}")

        def measure(rate: float) -> RateResult:
            try:
                return run_rate(rate, spec_args, site_path, model_path, log_root, say)
            except Exception as exc:  # noqa: BLE001 - a failed rate is a row, the search goes on
                say(f"[pipeline] {rate:>7.0f}/s: FAILED: {type(exc).__name__}: {exc}")
                return RateResult(rate=rate, why_not=f"run failed: {type(exc).__name__}: {exc}")

        rows = search_rates(measure, fixed,
                            args.search_from, args.search_step, args.resolution, args.max_rate)
        runs.append((spec, rows))
    meta["load_end"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print("\n\n".join(f"{spec}:\n\n" + format_table(rows, {**meta, "spec": spec_label(spec)}) for spec, rows in runs))
    if args.json:
        args.json.write_text(json.dumps({"meta": meta,
                                         "targets": {"rate": TARGET_RATE, "p99_ms_at_1000": TARGET_P99_MS},
                                         "specs": [{"spec": spec, "max_sustained": max_sustained(rows),
                                                    "rows": [asdict(r) for r in rows]} for spec, rows in runs]},
                                        indent=2, default=str) + "\n")
    if not args.keep_logs:
        import shutil

        shutil.rmtree(log_root, ignore_errors=True)
    return 0
