"""Helpers for integration tests with real processes and a real Zenoh router on 127.0.0.1.

Import what a test needs; importing the ``router`` fixture into a test module
makes pytest use it::

    from zenoh_helpers import client_config, router, start_service, stop_service, wait_alive  # noqa: F401

Everything listens on free ports with multicast scouting off; sessions are
opened with ``with`` so they are always closed. Waiting is by polling a
condition with a generous timeout, never by asserting on wall time.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from blepos.wire import codec
from blepos.runtime.bundles import sample_items
from blepos.runtime.service import ServiceRuntime
from blepos.runtime.session import zenoh_config
from blepos.wire.keys import Keys, bundle_head
from blepos.wire.schemas import ErrorReport, LosObservations, Observations, PoseEstimate, ServiceStats
from blepos.runtime.settings import BusSettings

__all__ = [
    "BusRecorder",
    "Pipeline",
    "ProbeHandler",
    "client_config",
    "free_port",
    "messages",
    "probe_runtime",
    "router",
    "service_output",
    "start_cli",
    "start_router",
    "start_service",
    "stop_service",
    "wait_alive",
    "wait_for",
    "wait_matching",
    "wait_settled",
]

STARTUP_TIMEOUT_S = 30.0

# A router in its own process (`blepos router` will do this too; tests do not depend on it).
_ROUTER_SCRIPT = textwrap.dedent(
    """
    import sys, threading
    import zenoh
    from blepos.runtime.session import zenoh_config
    from blepos.runtime.signals import on_signals

    stop = threading.Event()
    on_signals(stop.set)
    with zenoh.open(zenoh_config("router", listen=[sys.argv[1]])):
        print("ready", flush=True)
        stop.wait()
    """
)


def messages(cls, key: str, payload: bytes, encoding: str | None = None) -> list:
    """The messages of type ``cls`` one received sample carries: several when it is a bundle."""
    if bundle_head(key) is None:
        return [codec.decode(cls, payload, encoding)]
    return [codec.decode(cls, p, codec.ENCODING_MSGPACK) for _, p in sample_items(key, payload)]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond: Callable[[], bool], timeout: float = STARTUP_TIMEOUT_S, interval: float = 0.05) -> bool:
    """Poll ``cond`` until it is true (returns True) or ``timeout`` s passed (returns False)."""
    deadline = time.monotonic() + timeout
    while True:
        if cond():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval)


def client_config(endpoint: str) -> zenoh.Config:
    """Client config for a test session: connect to ``endpoint``, multicast scouting off."""
    return zenoh_config("client", connect=[endpoint])


def _log_file(prefix: str):
    return tempfile.NamedTemporaryFile(prefix=prefix, suffix=".log", delete=False)


def service_output(proc: subprocess.Popen) -> str:
    """Everything the process wrote to stderr (and stdout) so far."""
    path = getattr(proc, "log_path", None)
    if path is None:
        return ""
    try:
        return Path(path).read_text(errors="replace")
    except OSError as exc:
        return f"<cannot read {path}: {exc}>"


def start_process(args: list[str], name: str = "proc", env: dict[str, str] | None = None,
                  new_session: bool = False) -> subprocess.Popen:
    """Start ``args`` with stdout+stderr going to a temp file (``proc.log_path``, see :func:`service_output`).

    ``new_session=True`` makes it the leader of its own process group (to reach its children too).
    """
    log = _log_file(f"blepos-{name}-")
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=full_env,
                            start_new_session=new_session)
    log.close()
    proc.log_path = log.name  # type: ignore[attr-defined]
    return proc


def start_service(args: list[str], env: dict[str, str] | None = None) -> subprocess.Popen:
    """``python -m <args...>``, e.g. ``start_service(["blepos.services.ingest", "--site", p, ...])``."""
    return start_process([sys.executable, "-m", *args], name=args[0].rsplit(".", 1)[-1], env=env)


def stop_service(proc: subprocess.Popen, timeout: float = 15.0) -> int | None:
    """SIGTERM, wait up to ``timeout`` s; returns the exit code, or None (then it was killed)."""
    if proc.poll() is not None:
        return proc.returncode
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return None


def start_cli(args: list[str], name: str | None = None, env: dict[str, str] | None = None,
              new_session: bool = False) -> subprocess.Popen:
    """``python -m blepos.tools.cli <args...>``, the way ``blepos demo`` starts its processes."""
    return start_process([sys.executable, "-m", "blepos.tools.cli", *args], name=name or args[0], env=env,
                         new_session=new_session)


def _wait_or_kill(proc: subprocess.Popen, timeout: float) -> int | None:
    """Wait up to ``timeout`` s for ``proc`` (already signalled); SIGKILL it then. None if killed."""
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return None


def start_router(endpoint: str, cli: bool = False) -> subprocess.Popen:
    """A Zenoh router process listening on ``endpoint``; returns once it accepts TCP connections.

    ``cli=True`` runs ``blepos router`` (the project's router service) instead of the minimal script.
    """
    if cli:
        proc = start_cli(["router", "--listen", endpoint, "--log-format", "text"], name="router")
    else:
        proc = start_process([sys.executable, "-c", _ROUTER_SCRIPT, endpoint], name="router")
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)

    def accepting() -> bool:
        if proc.poll() is not None:
            raise RuntimeError(f"router exited with {proc.returncode}:\n{service_output(proc)}")
        try:
            with socket.create_connection((host, int(port)), timeout=0.5):
                return True
        except OSError:
            return False

    if not wait_for(accepting):
        stop_service(proc)
        raise RuntimeError(f"router on {endpoint} did not start:\n{service_output(proc)}")
    return proc


@pytest.fixture
def router() -> Iterator[str]:
    """A Zenoh router on a free port; yields its endpoint ``tcp/127.0.0.1:PORT``."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_router(endpoint)
    try:
        yield endpoint
    finally:
        rc = stop_service(proc)
        if rc not in (0, -signal.SIGTERM):
            print(f"router exit code {rc}:\n{service_output(proc)}")


def alive_ids(session: zenoh.Session, keys: Keys, service: str, timeout: float = 2.0) -> list[str]:
    """Keys of the live tokens of ``service`` (one per running instance)."""
    replies = session.liveliness().get(keys.alive(service, "*"), timeout=timeout)
    return [str(r.ok.key_expr) for r in replies if r.ok is not None]


def wait_alive(session: zenoh.Session, keys: Keys, service: str, timeout: float = STARTUP_TIMEOUT_S,
               proc: subprocess.Popen | None = None) -> list[str]:
    """Poll liveliness until ``service`` has a token; returns the token keys. Raises on timeout
    (or when ``proc`` exits first), with the process output in the message."""
    found: list[str] = []

    def ready() -> bool:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"{service} exited with {proc.returncode}:\n{service_output(proc)}")
        found[:] = alive_ids(session, keys, service, timeout=1.0)
        return bool(found)

    if not wait_for(ready, timeout, interval=0.1):
        out = service_output(proc) if proc is not None else ""
        raise TimeoutError(f"{service} not alive after {timeout} s\n{out}")
    return found


def wait_matching(publisher, timeout: float = STARTUP_TIMEOUT_S) -> None:
    """Wait until a subscriber matches ``publisher`` (its liveliness token alone can come first)."""
    def matching() -> bool:
        status = publisher.matching_status  # a MatchingStatus in zenoh-python 1.10 (the stub says bool)
        return bool(getattr(status, "matching", status))

    if not wait_for(matching, timeout):
        raise TimeoutError(f"no subscriber matched {publisher.key_expr} after {timeout} s")


class ProbeHandler:
    """Base of the runtime tests' handlers: no ticks, ``handled`` as the only counter."""

    handled = 0

    def tick(self, now_s):
        return []

    def counters(self):
        return {"handled": self.handled}


@contextlib.contextmanager
def probe_runtime(router_ep: str, handler, **settings) -> Iterator[tuple[ServiceRuntime, zenoh.Publisher]]:
    """A real ServiceRuntime ("probe", site "lab", subscribed to obs/**) in a thread of this process,
    with ``BusSettings(**settings)``, and a publisher on obs/t1 that it matches. On exit the runtime
    is stopped and must have ended within 20 s (a handler that blocks must be released first)."""
    keys = Keys("lab")
    rt = ServiceRuntime("probe", BusSettings(connect=[router_ep], stats_interval_s=0, **settings), keys, handler,
                        [keys.obs_all()])
    worker = threading.Thread(target=rt.run, name="probe-runtime", daemon=True)
    worker.start()
    try:
        with zenoh.open(client_config(router_ep)) as session:
            wait_alive(session, keys, "probe")
            pub = session.declare_publisher(keys.obs("t1"), congestion_control=zenoh.CongestionControl.BLOCK)
            wait_matching(pub)
            yield rt, pub
    finally:
        rt.stop()
        worker.join(20)
    assert not worker.is_alive(), "the runtime did not stop"


def wait_settled(counts: Callable[[], tuple], cond: Callable[[tuple], bool] = lambda c: True,
                 quiet_s: float = 2.0, timeout: float = 90.0, interval: float = 0.2,
                 check: Callable[[], None] | None = None) -> tuple[bool, tuple]:
    """Poll ``counts()`` until ``cond(counts)`` holds and the counts did not change for ``quiet_s``
    (wall clock, only as a bound for waiting), or ``timeout`` s passed.

    ``check`` is called on every poll (e.g. to raise when a process died).
    Returns (settled, last counts).
    """
    deadline = time.monotonic() + timeout
    last = counts()
    since = time.monotonic()
    while True:
        if check is not None:
            check()
        time.sleep(interval)
        now = counts()
        if now != last:
            last, since = now, time.monotonic()
        elif cond(now) and time.monotonic() - since >= quiet_s:
            return True, now
        if time.monotonic() >= deadline:
            return False, now


class BusRecorder:
    """Records obs, los, pose and error samples of a site; callbacks only append (never block).

    Payloads are decoded when read, outside the Zenoh callback threads. Use
    :meth:`counts` for polling and :meth:`poses` / :meth:`errors` / :meth:`obs`
    for the decoded messages (in arrival order).
    """

    KINDS = ("obs", "los", "pose", "errors")

    def __init__(self, session: zenoh.Session, keys: Keys):
        self._lock = threading.Lock()
        self._raw: dict[str, list[tuple[bytes, str]]] = {k: [] for k in self.KINDS}
        self.bundles = 0  # samples that were bundles (their items are recorded one by one)
        self._subs = [session.declare_subscriber(keys.all(kind), self._callback(kind)) for kind in self.KINDS]

    def _callback(self, kind: str):
        store = self._raw[kind]

        def on_sample(sample: zenoh.Sample) -> None:
            key, payload, enc = str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding)
            try:
                items = None if bundle_head(key) is None else sample_items(key, payload)
            except codec.DecodeError:
                items = None  # kept as it came: reading it fails where the test can see it
            with self._lock:
                if items is None:
                    store.append((payload, enc))
                else:
                    self.bundles += 1
                    store.extend((p, codec.ENCODING_MSGPACK) for _, p in items)

        return on_sample

    def counts(self) -> tuple[int, int, int, int]:
        """(obs, los, poses, errors) received so far."""
        with self._lock:
            return tuple(len(self._raw[k]) for k in self.KINDS)

    def _decode(self, kind: str, cls) -> list:
        with self._lock:
            items = list(self._raw[kind])
        return [codec.decode(cls, p, e) for p, e in items]

    def obs(self) -> list[Observations]:
        return self._decode("obs", Observations)

    def los(self) -> list[LosObservations]:
        return self._decode("los", LosObservations)

    def poses(self) -> list[PoseEstimate]:
        return self._decode("pose", PoseEstimate)

    def errors(self) -> list[ErrorReport]:
        return self._decode("errors", ErrorReport)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs = []


class Pipeline:
    """``blepos router`` + ingest + classifier + localizer as subprocesses, started with the same
    ``python -m blepos.tools.cli ...`` commands as ``blepos demo`` (text logs, no stats), on a free port.

    Use as a context manager: on exit every process still running gets SIGTERM (then SIGKILL
    after ``stop_timeout_s``), services first, the router last. ``exit_codes`` then holds each
    process's code (None: it had to be killed); processes killed on purpose with :meth:`kill`
    are kept in ``killed`` and not stopped again.
    """

    SERVICES = ("ingest", "classifier", "localizer")

    def __init__(self, site_path: Path, model_path: Path, spec: str = "PFG-C", stop_timeout_s: float = 20.0):
        from blepos.wire.site import load_site

        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.keys = Keys(load_site(site_path).site_id)
        self.stop_timeout_s = stop_timeout_s
        common = ["--site", str(site_path), "--connect", self.endpoint, "--log-format", "text",
                  "--stats-interval-s", "0"]
        self.commands = {
            "ingest": ["ingest", *common],
            "classifier": ["classifier", *common, "--model", str(model_path)],
            "localizer": ["localizer", *common, "--spec", spec],
        }
        self.router_proc: subprocess.Popen | None = None
        self.procs: dict[str, subprocess.Popen] = {}
        self.killed: list[tuple[str, subprocess.Popen]] = []
        self.exit_codes: dict[str, int | None] = {}

    def __enter__(self) -> Pipeline:
        try:
            self.router_proc = start_router(self.endpoint, cli=True)
            for name in self.SERVICES:
                self.start(name)
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self, name: str) -> subprocess.Popen:
        """Start (or restart) service ``name`` with its command."""
        proc = self.procs[name] = start_cli(self.commands[name], name=name)
        return proc

    def kill(self, name: str) -> int:
        """SIGKILL service ``name`` (no clean shutdown); returns its exit code."""
        proc = self.procs.pop(name)
        proc.kill()
        self.killed.append((name, proc))
        return proc.wait(self.stop_timeout_s)

    def check(self) -> None:
        """Raise if a process that should run has exited."""
        for name, proc in [("router", self.router_proc), *self.procs.items()]:
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"{name} exited with {proc.returncode}:\n{service_output(proc)[-3000:]}")

    def wait_alive(self, session: zenoh.Session, names=SERVICES, timeout: float = 60.0) -> None:
        """Wait for the liveliness token of the *running* process of each service (its default
        instance id ends with its pid), so a restarted service is not taken for its predecessor."""
        for name in names:
            proc = self.procs[name]

            def ready() -> bool:
                if proc.poll() is not None:
                    raise RuntimeError(f"{name} exited with {proc.returncode}:\n{service_output(proc)}")
                return any(k.endswith(f"-{proc.pid}") for k in alive_ids(session, self.keys, name, timeout=1.0))

            if not wait_for(ready, timeout, interval=0.1):
                raise TimeoutError(f"{name} (pid {proc.pid}) not alive after {timeout} s\n{service_output(proc)}")

    def stop(self) -> dict[str, int | None]:
        """SIGTERM to every running service (in parallel), then to the router; codes in ``exit_codes``."""
        # one SIGTERM each: a second one could land after the service's own handler is gone
        # (interpreter shutdown restores the default action) and kill a clean stop
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for name, proc in self.procs.items():
            self.exit_codes[name] = _wait_or_kill(proc, self.stop_timeout_s)
        if self.router_proc is not None:
            self.exit_codes["router"] = stop_service(self.router_proc, self.stop_timeout_s)
        return self.exit_codes

    def stats(self, timeout: float = 3.0) -> str:
        """Every running service's counters (its ``stats/`` queryable), one line each, for assertion
        messages; what went wrong is often in a counter, not in a log line."""
        lines = []
        try:
            with zenoh.open(client_config(self.endpoint)) as session:
                for reply in session.get(self.keys.stats("*", "*"), timeout=timeout):
                    if reply.ok is not None:
                        st = codec.decode(ServiceStats, reply.ok.payload.to_bytes(), str(reply.ok.encoding))
                        lines.append(f"{st.service}: {st.counters}")
        except Exception as exc:  # noqa: BLE001 - diagnosis only
            lines.append(f"<stats not available: {type(exc).__name__}: {exc}>")
        return "\n".join(["--- counters:", *sorted(lines)])

    def logs(self, tail: int = 2000) -> str:
        """The last ``tail`` characters of every process's log, for assertion messages."""
        procs = [("router", self.router_proc), *self.procs.items(), *self.killed]
        return "\n".join(f"--- {name} (rc {p.returncode}):\n{service_output(p)[-tail:]}"
                         for name, p in procs if p is not None)
