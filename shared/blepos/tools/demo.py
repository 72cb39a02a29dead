"""`blepos demo`: the whole system on this machine, on a bundled real recording."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

BUNDLED = {
    "site": "kolakowski_site.json",
    "robot": "kolakowski_robot.jsonl.gz",
    "calibration": "kolakowski_calibration.jsonl.gz",
    "model": "kolakowski_model.npz",
}


def bundled(name: str) -> Path:
    """Path of a file shipped in blepos/data (derived from Kolakowski 2021, CC BY 4.0)."""
    return Path(str(files("blepos") / "data" / BUNDLED[name]))


import argparse
import bisect
import math
import signal
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import zenoh

from blepos.wire import codec
from blepos.runtime.bundles import sample_items
from blepos.runtime.session import zenoh_config
from blepos.wire.keys import Keys
from blepos.core.metrics import percentiles, rmse
from blepos.wire.recording import read_recording
from blepos.tools.replay import replay
from blepos.wire.schemas import ErrorReport, LosObservations, Observations, PoseEstimate
from blepos.wire.site import load_site
from blepos.runtime.helpfmt import DefaultsHelpFormatter

SERVICES = ("ingest", "classifier", "localizer")
DASHBOARD_PORT = 8080
LOOP_GAP_S = 1.0  # data time between the end of one looped pass and the start of the next


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def dashboard_available() -> bool:
    """Whether the map's web server (starlette, uvicorn, core dependencies) can be imported."""
    import importlib.util

    try:
        return all(importlib.util.find_spec(m) is not None for m in ("starlette", "uvicorn"))
    except (ImportError, ValueError):  # a module blocked in sys.modules
        return False


def port_or_free(port: int) -> int:
    """``port`` if it can be bound on 127.0.0.1 now, else a free one."""
    try:
        with socket.socket() as s:
            s.bind(("127.0.0.1", port))
        return port
    except OSError:
        return free_port()


class Processes:
    """Child processes of the demo, logs in a folder, stopped with SIGTERM (then SIGKILL)."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: list = []

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "wb")
        self.logs.append(log)
        p = subprocess.Popen([sys.executable, "-m", "blepos.tools.cli", *args], stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL)
        self.procs[name] = p
        return p

    def close(self) -> None:
        for log in self.logs:
            log.close()

    def check(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None:
                tail = (self.log_dir / f"{name}.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"{name} exited with code {p.returncode}:\n{tail}")

    def stop(self, timeout_s: float = 10.0) -> dict[str, int | None]:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        codes = {}
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = p.wait()
        return codes


def wait_alive(session: zenoh.Session, keys: Keys, services, procs: Processes, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    missing = set(services)
    while missing and time.monotonic() < deadline:
        procs.check()
        for r in session.liveliness().get(keys.alive("*", "*"), timeout=1.0):
            if r.ok is not None:
                missing.discard(str(r.ok.key_expr).split("/")[-2])
        if missing:
            time.sleep(0.1)
    if missing:
        raise RuntimeError(f"services not alive after {timeout_s} s: {sorted(missing)}")


class Collector:
    """Subscriber callbacks that only append (never block), read after the run."""

    def __init__(self, stages: bool = False):
        self.lock = threading.Lock()
        self.poses: list[tuple[float, PoseEstimate]] = []
        self.n_obs = 0
        self.n_los = 0
        self.errors: list[ErrorReport] = []
        self.stages = stages  # keep each obs and los sample's arrival, read after the run
        self.raw: dict[str, list[tuple[float, str, bytes]]] = {"obs": [], "los": []}

    def on_pose(self, s):
        msg = codec.decode(PoseEstimate, s.payload.to_bytes(), str(s.encoding))
        with self.lock:
            self.poses.append((time.time(), msg))

    def on_obs(self, s):
        self._keep("obs", s)
        n = len(sample_items(str(s.key_expr), s.payload.to_bytes()))  # a bundle carries several
        with self.lock:
            self.n_obs += n

    def on_los(self, s):
        self._keep("los", s)
        n = len(sample_items(str(s.key_expr), s.payload.to_bytes()))
        with self.lock:
            self.n_los += n

    def _keep(self, kind: str, s) -> None:
        if self.stages:
            self.raw[kind].append((time.time(), str(s.key_expr), s.payload.to_bytes()))

    def stage_times(self) -> dict[str, list[tuple[str, float, float]]]:
        """(target, t_s, arrival wall time) of every obs and los received (with ``stages``)."""
        out = {}
        for kind, tp in (("obs", Observations), ("los", LosObservations)):
            out[kind] = [(m.target_id, m.t_s, wall) for wall, key, payload in self.raw[kind]
                         for _, b in sample_items(key, payload) for m in (codec.decode(tp, b),)]
        return out

    def on_error(self, s):
        msg = codec.decode(ErrorReport, s.payload.to_bytes(), str(s.encoding))
        with self.lock:
            self.errors.append(msg)


def run_demo(speed: float = 10.0, loop: bool = False, spec: str | None = None, recording: Path | None = None,
             site_path: Path | None = None, model_path: Path | None = None, quiet: bool = False,
             out=sys.stdout, dashboard: bool = True, dashboard_port: int = DASHBOARD_PORT,
             open_browser: bool = False, keep_logs: bool = False, stages: bool = False) -> dict:
    """Run router + ingest + classifier + localizer (+ the dashboard), replay a recording (again and
    again with ``loop``, each pass restamped to follow the last), return the summary. The service logs
    are in a temporary folder, removed at the end unless a service failed or ``keep_logs``. ``stages``:
    the summary also splits the latency at obs and los arrival (:func:`stage_latencies`)."""
    rec_path = recording or bundled("robot")
    site_path = site_path or bundled("site")
    model_path = model_path or bundled("model")
    rec = read_recording(rec_path)
    site = load_site(site_path)
    keys = Keys(site.site_id)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log_dir = Path(tempfile.mkdtemp(prefix="blepos-demo-"))
    procs = Processes(log_dir)
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, file=out, flush=True))
    say(f"blepos demo: router on {endpoint}; service logs in {log_dir} (removed at a clean end)")
    common = ["--site", str(site_path), "--connect", endpoint, "--log-format", "text", "--stats-interval-s", "0"]
    procs.start("router", ["router", "--listen", endpoint, "--log-format", "text"])
    procs.start("ingest", ["ingest", *common])
    procs.start("classifier", ["classifier", *common, "--model", str(model_path)])
    procs.start("localizer", ["localizer", *common, "--model", str(model_path),
                              *(["--spec", spec] if spec else [])])
    services = SERVICES
    url = None
    if dashboard and dashboard_available():
        port = port_or_free(dashboard_port)
        url = f"http://127.0.0.1:{port}/"
        procs.start("dashboard", ["dashboard", *common, "--http-port", str(port)])
        services = (*SERVICES, "dashboard")
    elif dashboard:
        say("live map: not available (starlette or uvicorn cannot be imported; reinstall blepos)")
    col = Collector(stages)
    published: list[tuple[float, float]] = []  # (t_s, wall) per scan
    try:
        with zenoh.open(zenoh_config("client", [endpoint])) as session:
            subs = [
                session.declare_subscriber(keys.pose_all(), col.on_pose),
                session.declare_subscriber(keys.obs_all(), col.on_obs),
                session.declare_subscriber(keys.los_all(), col.on_los),
                session.declare_subscriber(keys.errors_all(), col.on_error),
            ]
            wait_alive(session, keys, services, procs)
            if url is not None:
                say(f"live map: {url}")
                if open_browser:
                    import webbrowser

                    webbrowser.open(url)
            pace = f"at {speed:g}x" if speed > 0 else "as fast as possible"
            say(f"services alive; replaying {len(rec.scans)} scans of {rec_path.name} {pace} "
                f"({rec.scans[-1].t_s - rec.scans[0].t_s:.0f} s of data)")
            stop = threading.Event()
            truth_target = next(iter(rec.truth), None)
            last_print = [time.monotonic()]
            t0 = rec.scans[0].t_s
            period = rec.scans[-1].t_s - t0 + LOOP_GAP_S  # pass k is restamped by k periods

            def on_publish(scan, wall):
                published.append((scan.t_s, wall))
                if not quiet and time.monotonic() - last_print[0] > 1.0 and col.poses:
                    last_print[0] = time.monotonic()
                    with col.lock:
                        _, p = col.poses[-1]
                    msg = f"  t={p.t_s - t0:6.1f} s  {p.target_id}: ({p.x_m:5.2f}, {p.y_m:5.2f}) m"
                    if truth_target is not None and p.target_id in rec.truth:
                        xy = rec.truth_at(p.target_id, t0 + (p.t_s - t0) % period)
                        if np.all(np.isfinite(xy)):
                            msg += (f"  truth ({xy[0]:5.2f}, {xy[1]:5.2f})  error "
                                    f"{float(np.hypot(p.x_m - xy[0], p.y_m - xy[1])):4.2f} m")
                    if p.classifier_version != "unclassified":
                        msg += f"  NLOS: {','.join(p.anchors_nlos) or '-'}"
                    msg += f"  [{p.spec}]"
                    say(msg)

            k = 0
            try:
                while True:
                    replay(session, keys, rec, speed=speed, stop=stop, on_publish=on_publish,
                           t_offset_s=k * period)
                    procs.check()
                    if not loop:
                        break
                    k += 1
            except KeyboardInterrupt:
                if not loop:
                    raise
                say(f"stopping after {k} full pass(es)")  # Ctrl-C ends a looped demo: summary as usual
            # let the pipeline drain: ingest flushes after its idle time, then los and poses follow
            deadline = time.monotonic() + 15.0
            last = -1
            while time.monotonic() < deadline:
                time.sleep(0.5)
                with col.lock:
                    n = len(col.poses)
                if n == last and n >= col.n_obs > 0:
                    break
                last = n
            for s in subs:
                s.undeclare()
    finally:
        codes = procs.stop()
        procs.close()
        if not keep_logs and all(c == 0 for c in codes.values()):
            shutil.rmtree(log_dir, ignore_errors=True)
    summary = summarize(col, published, rec, len(rec.scans), rec.scans[-1].t_s - rec.scans[0].t_s + LOOP_GAP_S)
    if stages:
        summary["stages_ms"] = stage_latencies(col, published)
    summary["exit_codes"] = codes
    summary["log_dir"] = str(log_dir) if log_dir.exists() else None
    if not quiet:
        print_summary(summary, out)
    return summary


def summarize(col: Collector, published, rec, n_scans, period_s: float = math.inf) -> dict:
    """The run's numbers; ``period_s``: the restamping of a looped replay (pass k shifted by k periods)."""
    pub_t = [t for t, _ in published]
    t0 = rec.scans[0].t_s if rec.scans else 0.0
    pub_w = [w for _, w in published]
    lat, est, true = [], [], []
    for wall, p in col.poses:
        i = bisect.bisect_right(pub_t, p.t_s) - 1
        if i >= 0:
            lat.append((wall - pub_w[i]) * 1e3)
        if p.target_id in rec.truth:
            xy = rec.truth_at(p.target_id, t0 + (p.t_s - t0) % period_s if math.isfinite(period_s) else p.t_s)
            if np.all(np.isfinite(xy)):
                est.append((p.x_m, p.y_m))
                true.append(xy)
    lost = max(0, col.n_obs - col.n_los) + max(0, col.n_obs - len(col.poses))
    lat_pc = percentiles(np.asarray(lat), (50, 99)) if lat else {50: float("nan"), 99: float("nan")}
    return {
        "scans_published": len(published), "scans_in_recording": n_scans, "obs": col.n_obs, "los": col.n_los,
        "poses": len(col.poses), "errors": len(col.errors),
        "spec": col.poses[-1][1].spec if col.poses else None,
        "unclassified_poses": sum(1 for _, p in col.poses if p.classifier_version == "unclassified"),
        "rmse_m": rmse(np.asarray(est), np.asarray(true)) if est else float("nan"),
        "latency_ms_p50": lat_pc[50], "latency_ms_p99": lat_pc[99], "lost": lost,
    }


def stage_latencies(col: Collector, published) -> dict[str, dict[str, float]]:
    """Where the scan-to-pose latency goes, p50 / p99 ms each, measured from the same scan as the pose's
    (the last published at or before the epoch's t_s): its obs leaving ingest (the window and the
    re-order hold in data time, ingest's batching), its los (the classifier), its pose (the localizer);
    and the localizer's own share (PoseEstimate.latency_ms: input received -> its batch's filter
    starts)."""
    pub_t = [t for t, _ in published]
    pub_w = [w for _, w in published]

    def since_scan(t_s: float, wall: float) -> float | None:
        i = bisect.bisect_right(pub_t, t_s) - 1
        return (wall - pub_w[i]) * 1e3 if i >= 0 else None

    times = col.stage_times()
    arrivals = {k: {(tid, t): w for tid, t, w in v} for k, v in times.items()}
    rows = {"scan -> obs": [since_scan(t, w) for _, t, w in times["obs"]],
            "scan -> los": [since_scan(t, w) for _, t, w in times["los"]],
            "scan -> pose": [since_scan(p.t_s, w) for w, p in col.poses],
            "obs -> los": [(w - arrivals["obs"][k]) * 1e3 for k, w in arrivals["los"].items() if k in arrivals["obs"]],
            "los -> pose": [(w - arrivals["los"][(p.target_id, p.t_s)]) * 1e3 for w, p in col.poses
                            if (p.target_id, p.t_s) in arrivals["los"]],
            "localizer wait": [p.latency_ms for _, p in col.poses if p.latency_ms is not None]}
    out = {}
    for name, v in rows.items():
        v = np.asarray([x for x in v if x is not None], float)
        if len(v):
            pc = percentiles(v, (50, 99))
            out[name] = {"p50": pc[50], "p99": pc[99]}
    return out


def _uses_classifier(spec: str | None) -> bool:
    from blepos.engine.spec import parse_spec

    try:
        return spec is not None and parse_spec(spec).uses_classifier
    except ValueError:
        return False


def print_summary(s: dict, out=sys.stdout) -> None:
    print("\nsummary", file=out)
    # a spec with the classifier (PFG-C, PFL-C) weighs each reading by its p(LOS); a pose it had to filter
    # without (no los in time) is counted. A spec without it never uses the classifier: nothing to count
    fallback = (f" ({s['unclassified_poses']} filtered without the classifier's p(LOS): its los came too late)"
                if _uses_classifier(s.get("spec")) else "")
    print(f"  scans published {s['scans_published']} / {s['scans_in_recording']}; obs {s['obs']}, "
          f"los {s['los']}, poses {s['poses']}{fallback}; error reports {s['errors']}", file=out)
    spec = s.get("spec")
    print(f"  filter: {spec}" + ("" if spec is None or _uses_classifier(spec) else
                                 " (a filter without the LOS/NLOS classifier)"), file=out)
    print(f"  RMSE against ground truth: {s['rmse_m']:.2f} m", file=out)
    print(f"  scan-to-pose latency: p50 {s['latency_ms_p50']:.1f} ms, p99 {s['latency_ms_p99']:.1f} ms", file=out)
    print(f"  messages lost: {s['lost']}", file=out)
    for name, v in s.get("stages_ms", {}).items():
        print(f"    {name:15s} p50 {v['p50']:7.1f} ms, p99 {v['p99']:7.1f} ms", file=out)
    bad = {k: v for k, v in s["exit_codes"].items() if v != 0}
    if bad:
        print(f"  services that did not stop cleanly: {bad} (logs kept in {s['log_dir']})", file=out)


def _interrupt(*_args) -> None:
    raise KeyboardInterrupt


def main(argv=None) -> int:
    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, 
        prog="blepos demo",
        description="Start a Zenoh router and the ingest, classifier and localizer services on this machine, "
                    "replay a bundled real recording (Kolakowski 2021 robot track, CC BY 4.0), show live poses "
                    "against ground truth and end with RMSE, latency and lost messages.",
    )
    p.add_argument("--speed", type=float, default=10.0, help="replay speed factor (1 = real time, 352 s for the bundled track; 0 = as fast as possible)")
    p.add_argument("--loop", action="store_true",
                   help="replay again and again until Ctrl-C, each pass restamped to follow the last")
    p.add_argument("--spec", default=None,
                   help="filter spec, e.g. PFG-C or PFL+wall-loss+walls+tuned (default: the model's choice)")
    p.add_argument("--recording", type=Path, help="another recording (with --site and --model)")
    p.add_argument("--site", type=Path, help="site file of --recording (default: the bundled flat's)")
    p.add_argument("--model", type=Path, help="model file for --site (default: the bundled flat's)")
    p.add_argument("--dashboard-port", type=int, default=DASHBOARD_PORT,
                   help="port of the live map page (default %(default)s; a free one if taken)")
    p.add_argument("--no-dashboard", action="store_true", help="do not start the live map page")
    p.add_argument("--open", action="store_true", help="open the live map page in a browser")
    p.add_argument("--keep-logs", action="store_true",
                   help="keep the services' log folder (default: removed at a clean end, kept when one fails)")
    p.add_argument("--stages", action="store_true",
                   help="also say where the latency goes: scan to obs (ingest), to los (classifier), to pose")
    args = p.parse_args(argv)
    # SIGTERM stops the services as Ctrl-C does (run_demo's finally) instead of orphaning them
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        s = run_demo(args.speed, args.loop, args.spec, args.recording, args.site, args.model,
                     dashboard=not args.no_dashboard, dashboard_port=args.dashboard_port, open_browser=args.open,
                     keep_logs=args.keep_logs, stages=args.stages)
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: run_demo has stopped the services already
        print("blepos demo: interrupted; router and services stopped", file=sys.stderr)
        return 130
    except (OSError, ValueError, RuntimeError) as exc:  # a bad file, a service that could not start
        print(f"blepos demo: {exc}", file=sys.stderr)
        return 1
    ok = s["lost"] == 0 and all(v == 0 for v in s["exit_codes"].values())
    return 0 if ok else 1
