"""Zenoh key expressions of blepos, built in one place.

Every key is ``{prefix}/{site}/{kind}/{chunk}[/{chunk}]`` (docs/architecture.md, keys table):

=====================================  ==================  ====================
key                                    builder             payload
=====================================  ==================  ====================
``{p}/{site}/scan/{source}``           ``Keys.scan``       ScanReport
``{p}/{site}/obs/{target}``            ``Keys.obs``        Observations
``{p}/{site}/los/{target}``            ``Keys.los``        LosObservations
``{p}/{site}/pose/{target}``           ``Keys.pose``       PoseEstimate
``{p}/{site}/model/classifier``        ``Keys.model``      ClassifierModelInfo
``{p}/{site}/calib/{target}``          ``Keys.calib``      CalibBatch
``{p}/{site}/errors/{service}``        ``Keys.errors``     ErrorReport
``{p}/{site}/alive/{service}/{id}``    ``Keys.alive``      liveliness token
``{p}/{site}/health/{anchor}``         ``Keys.health``     BeaconHealth
``{p}/{site}/selfcal/{instance}``      ``Keys.selfcal``    SelfCalEstimate
``{p}/{site}/stats/{service}/{id}``    ``Keys.stats``      ServiceStats (queryable)
``{p}/{site}/obs/bundle/{id}``         ``Keys.bundle``     Columns of Observations
``{p}/{site}/los/bundle/{id}``         ``Keys.bundle``     Columns of LosObservations
=====================================  ==================  ====================

A *bundle* carries the obs (or los) that one call of a service's handler made,
for many targets, in one Zenoh put (:class:`blepos.wire.schemas.Columns`; see
:mod:`blepos.runtime.bundles`). Its key has one chunk more than a target's, so it cannot be
mistaken for one (a target may be called ``bundle``), and ``obs/**`` matches
both: subscriptions and access rules written for ``obs/**`` cover bundles.

Ids that go into a key (site, source, target, anchor, service, instance) must be
one valid *key chunk*; see :func:`valid_chunk` for the rule. The pydantic type
:data:`KeyChunk` applies the same rule to the ids inside messages, so an id that
passed schema validation can always be put into a key.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from typing import Annotated, NamedTuple

from pydantic import AfterValidator

__all__ = [
    "DEFAULT_PREFIX",
    "BUNDLE_KINDS",
    "KINDS",
    "MAX_CHUNK_LEN",
    "KeyChunk",
    "KeyChunks",
    "KeyParseError",
    "Keys",
    "ParsedKey",
    "bundle_head",
    "check_chunk",
    "check_chunks",
    "chunk_problem",
    "valid_chunk",
    "valid_chunks",
]

DEFAULT_PREFIX = "blepos"
MAX_CHUNK_LEN = 128
# Characters that Zenoh gives a meaning inside a key expression or selector:
# '/' separates chunks, '*' and '$*' are wildcards, '?' starts the selector
# parameters, '#' is reserved.
_FORBIDDEN = frozenset("/*$?#")

# kind -> number of chunks after it
KINDS: dict[str, int] = {
    "scan": 1,
    "obs": 1,
    "los": 1,
    "pose": 1,
    "truth": 1,
    "model": 1,
    "calib": 1,
    "errors": 1,
    "alive": 2,
    "health": 1,
    "selfcal": 1,
    "stats": 2,
}

BUNDLE_KINDS = ("obs", "los")
"""Kinds whose messages may travel in bundles, ``{kind}/bundle/{instance}`` (:meth:`Keys.bundle`)."""
_BUNDLE = "bundle"


# every printable ASCII character but space and _FORBIDDEN; first character not '@'
_VALID_CHUNK = re.compile(
    "(?!@)[" + "".join(re.escape(chr(c)) for c in range(0x21, 0x7F) if chr(c) not in _FORBIDDEN)
    + "]{1,%d}" % MAX_CHUNK_LEN)


def chunk_problem(s: object) -> str | None:
    """Why ``s`` is not a valid single key chunk, or None when it is.

    The rule: a non-empty ``str`` of at most 128 characters, every character
    printable ASCII other than space (0x21..0x7E), none of ``/ * $ ? #``, and
    not starting with ``@`` (Zenoh 1.x treats ``@``-chunks as verbatim: a
    wildcard subscription would not match them).
    """
    if not isinstance(s, str):
        return f"must be a string, got {type(s).__name__}"
    # fast path (every id of every message passes here): one compiled match, the loop below only
    # runs to name the problem of an invalid id
    if _VALID_CHUNK.fullmatch(s) is not None:
        return None
    if not s:
        return "must not be empty"
    if len(s) > MAX_CHUNK_LEN:
        return f"must be at most {MAX_CHUNK_LEN} characters, got {len(s)}"
    if s[0] == "@":
        return "must not start with '@' (Zenoh verbatim chunk)"
    for c in s:
        if not ("\x21" <= c <= "\x7e"):
            return f"must be printable ASCII without spaces, found {c!r}"
        if c in _FORBIDDEN:
            return f"must not contain {c!r} (one of / * $ ? #)"
    return None


def valid_chunk(s: object) -> bool:
    """True when ``s`` can be used as one Zenoh key chunk (rule in :func:`chunk_problem`)."""
    return (s.__class__ is str and _valid_str(s)) or chunk_problem(s) is None


@functools.lru_cache(maxsize=8192)
def _valid_str(s: str) -> bool:
    return _VALID_CHUNK.fullmatch(s) is not None


def check_chunk(s: str) -> str:
    """Return ``s`` unchanged, or raise ValueError naming the problem."""
    # every id of every decoded message comes here, and ids repeat (anchors, targets): a cache hit
    # is cheaper than the match
    if s.__class__ is str and _valid_str(s):
        return s
    problem = chunk_problem(s)
    if problem is not None:
        raise ValueError(f"invalid id {s!r}: {problem}")
    return s


KeyChunk = Annotated[str, AfterValidator(check_chunk)]
"""An id usable as a single Zenoh key chunk (see :func:`chunk_problem`)."""


@functools.lru_cache(maxsize=4096)
def _valid_tuple(ids: tuple[str, ...]) -> bool:
    return all(s.__class__ is str and _valid_str(s) for s in ids)


def check_chunks(ids: tuple[str, ...]) -> tuple[str, ...]:
    """Return ``ids`` unchanged, or raise ValueError naming the first invalid one and its index."""
    # one call for the whole tuple, cached by it: the anchors of a message come in the same few
    # sets again and again (cheaper than one call per id from pydantic, ~10 a message)
    if _valid_tuple(ids):
        return ids
    for i, s in enumerate(ids):
        problem = chunk_problem(s)
        if problem is not None:
            raise ValueError(f"invalid id {s!r} at index {i}: {problem}")
    return ids


def valid_chunks(ids: tuple[str, ...]) -> bool:
    """True when every id of the tuple ``ids`` is a valid chunk (cached by the tuple, as :func:`check_chunks`)."""
    return _valid_tuple(ids)


KeyChunks = Annotated[tuple[str, ...], AfterValidator(check_chunks)]
"""A tuple of ids, each a :data:`KeyChunk`, checked in one call (error: the first bad one, its index)."""


class KeyParseError(ValueError):
    """A key expression that is not a blepos key of this prefix and site."""


class ParsedKey(NamedTuple):
    """Result of :meth:`Keys.parse`: the kind (``"scan"``, ...) and the chunks after it."""

    kind: str
    rest: tuple[str, ...]


def _arg(s: str) -> str:
    # Builder arguments are ids or the wildcards '*' (one chunk) / '**' (any).
    if s in ("*", "**"):
        return s
    return check_chunk(s)


@functools.lru_cache(maxsize=65536)
def _build_key(base: str, kind: str, chunks: tuple[str, ...]) -> str:
    """``{base}/{kind}/{chunks...}``, checked; cached (a service builds the same keys again and
    again, one per message; an invalid id raises and is not cached)."""
    if kind not in KINDS:
        raise ValueError(f"unknown key kind {kind!r}; known: {sorted(KINDS)}")
    if len(chunks) != KINDS[kind]:
        raise ValueError(f"kind {kind!r} takes {KINDS[kind]} chunk(s), got {len(chunks)}")
    return "/".join((base, kind, *(_arg(c) for c in chunks)))


def bundle_head(key: str) -> str | None:
    """For a concrete bundle key ``{prefix}/{site}/{kind}/bundle/{instance}``, the head of its items'
    keys, ``{prefix}/{site}/{kind}/``; None for any other key. No other key has this shape (only obs
    and los bundle, and a target's key has one chunk after the kind)."""
    if "/" + _BUNDLE + "/" not in key:
        return None
    head, b, inst = key.rsplit("/", 2) if key.count("/") >= 4 else ("", "", "")
    if b != _BUNDLE or head.rpartition("/")[2] not in BUNDLE_KINDS or not valid_chunk(inst):
        return None
    return head + "/"


@functools.lru_cache(maxsize=4096)
def _bundle_kind(base: str, key: str) -> str | None:
    head = bundle_head(key)
    if head is None or head.count("/") != base.count("/") + 2 or not head.startswith(base + "/"):
        return None
    return head[len(base) + 1:-1]


@dataclass(frozen=True)
class Keys:
    """Key expressions for one site under one prefix.

    ``prefix`` may have several chunks (``"acme/blepos"``). Builders take an id
    or a wildcard (``"*"``, the default, matches one chunk); ``*_all()`` give the
    ``**`` form for subscriptions.

    >>> k = Keys(site="lab")
    >>> k.scan("phone1"), k.scan_all()
    ('blepos/lab/scan/phone1', 'blepos/lab/scan/**')
    """

    site: str
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        check_chunk(self.site)
        for chunk in self.prefix.split("/"):
            if chunk_problem(chunk) is not None:
                raise ValueError(f"invalid prefix {self.prefix!r}: chunk {chunk!r} {chunk_problem(chunk)}")

    @property
    def base(self) -> str:
        """``{prefix}/{site}``."""
        return f"{self.prefix}/{self.site}"

    def key(self, kind: str, *chunks: str) -> str:
        """Generic builder: ``{prefix}/{site}/{kind}/{chunks...}``."""
        return _build_key(self.base, kind, chunks)

    def all(self, kind: str) -> str:
        """``{prefix}/{site}/{kind}/**``: everything of one kind."""
        if kind not in KINDS:
            raise ValueError(f"unknown key kind {kind!r}; known: {sorted(KINDS)}")
        return f"{self.base}/{kind}/**"

    def everything(self) -> str:
        """``{prefix}/{site}/**``."""
        return f"{self.base}/**"

    # One builder per row of the key table.
    def scan(self, source: str = "*") -> str:
        return self.key("scan", source)

    def obs(self, target: str = "*") -> str:
        return self.key("obs", target)

    def los(self, target: str = "*") -> str:
        return self.key("los", target)

    def pose(self, target: str = "*") -> str:
        return self.key("pose", target)

    def truth(self, target: str = "*") -> str:
        return self.key("truth", target)

    def model(self, name: str = "classifier") -> str:
        return self.key("model", name)

    def model_classifier(self) -> str:
        return self.model("classifier")

    def calib(self, target: str = "*") -> str:
        return self.key("calib", target)

    def errors(self, service: str = "*") -> str:
        return self.key("errors", service)

    def alive(self, service: str = "*", id: str = "*") -> str:  # noqa: A002 - the table's name
        return self.key("alive", service, id)

    def health(self, anchor: str = "*") -> str:
        return self.key("health", anchor)

    def selfcal(self, instance: str = "*") -> str:
        return self.key("selfcal", instance)

    def stats(self, service: str = "*", id: str = "*") -> str:  # noqa: A002 - as alive()
        return self.key("stats", service, id)

    def bundle(self, kind: str, instance: str) -> str:
        """``{prefix}/{site}/{kind}/bundle/{instance}``: the bundles of ``kind`` (obs or los) that
        one service instance publishes."""
        if kind not in BUNDLE_KINDS:
            raise ValueError(f"kind {kind!r} does not travel in bundles; bundled kinds: {', '.join(BUNDLE_KINDS)}")
        return "/".join((self.base, kind, _BUNDLE, _arg(instance)))

    def bundle_kind(self, key: str) -> str | None:
        """The kind (obs or los) when ``key`` is a concrete bundle key of this site, else None."""
        return _bundle_kind(self.base, key) if "/" + _BUNDLE + "/" in key else None

    def scan_all(self) -> str:
        return self.all("scan")

    def obs_all(self) -> str:
        return self.all("obs")

    def los_all(self) -> str:
        return self.all("los")

    def pose_all(self) -> str:
        return self.all("pose")

    def truth_all(self) -> str:
        return self.all("truth")

    def model_all(self) -> str:
        return self.all("model")

    def calib_all(self) -> str:
        return self.all("calib")

    def errors_all(self) -> str:
        return self.all("errors")

    def alive_all(self) -> str:
        return self.all("alive")

    def health_all(self) -> str:
        return self.all("health")

    def parse(self, key: str) -> ParsedKey:
        """Split a concrete key of this prefix and site into ``(kind, rest)``.

        ``parse("blepos/lab/alive/ingest/1") == ("alive", ("ingest", "1"))``.
        Raises :class:`KeyParseError` for another prefix or site, an unknown
        kind, a wrong number of chunks, or chunks that are not valid ids
        (wildcards included).
        """
        if not isinstance(key, str):
            raise KeyParseError(f"key must be a string, got {type(key).__name__}")
        return _parse(self.base, key)


@functools.lru_cache(maxsize=65536)
def _parse(base: str, key: str) -> ParsedKey:
    """:meth:`Keys.parse`, cached: every input of a service is parsed, and the same keys come again
    and again (one per target and kind); a key that raises is not cached."""
    head = base + "/"
    if not key.startswith(head):
        raise KeyParseError(f"key {key!r} is not under {base!r}")
    parts = key[len(head):].split("/")
    kind, rest = parts[0], tuple(parts[1:])
    if kind not in KINDS:
        raise KeyParseError(f"key {key!r}: unknown kind {kind!r}")
    if len(rest) != KINDS[kind]:
        raise KeyParseError(f"key {key!r}: kind {kind!r} takes {KINDS[kind]} chunk(s), got {len(rest)}")
    for chunk in rest:
        problem = chunk_problem(chunk)
        if problem is not None:
            raise KeyParseError(f"key {key!r}: chunk {chunk!r} {problem}")
    return ParsedKey(kind, rest)
