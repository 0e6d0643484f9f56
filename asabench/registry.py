"""The results registry: an SQLite index of runs, learning curves and evaluations.

Layout of a results directory ``root``::

    root/registry.sqlite        the index (WAL mode)
    root/runs/<run_id>/         one folder per run (checkpoints live there; this
                                module only names the folder, it never writes it)

Several processes (local workers, Ray tasks on one host, a report reading while
training writes) may use one registry at the same time.  Therefore:

* every operation opens its own short-lived connection, so a ``Registry`` object
  holds no SQLite handle and may be pickled or used in any thread;
* every write is one ``BEGIN IMMEDIATE`` transaction: the write lock is taken up
  front, so a read-then-write (claiming a run) can never interleave with another
  writer, and a writer that waits does so inside SQLite's busy handler (30 s)
  rather than failing at once;
* the journal is in WAL mode, so readers never block writers and a process killed
  mid-write leaves the database consistent (the half-written transaction is
  simply not there).

Nothing in this module deletes stored results.

Errors are :class:`RegistryError` (or a subclass) with one-line messages; any
SQLite failure (corrupt file, lock held for more than the busy timeout, disk
full) is turned into a ``RegistryError`` that names the database file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import functools
import hashlib
import json
import math
import os
import re
import socket
import sqlite3
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Iterator, Sequence

if TYPE_CHECKING:  # pandas is only needed for the frame helpers; keep CLI start-up light.
    import pandas as pd

__all__ = [
    "SCHEMA_VERSION",
    "DB_NAME",
    "RUNS_DIR",
    "EVAL_IDENTITY",
    "RegistryError",
    "RunNotFoundError",
    "RunBusyError",
    "Registry",
    "default_root",
    "canonical_json",
    "config_hash",
    "identifying",
    "make_run_id",
    "make_eval_id",
    "eval_identity",
]

# 2: run_segments (which code version and device trained which part of a resumed run).
# 3: evaluations.diverged (how many of a cell's episodes ended in a diverged simulation).
# 4: run_segments.seeds (the seeds one vmapped program trained together in that stretch).
# 5: evaluations.threat, attacker_mode, artifact (NULL: the defaults every older row has) and the
#    robustness table (the attack portfolio's per-seed worst case, `asabench robustness`).
SCHEMA_VERSION = 5
DB_NAME = "registry.sqlite"
REGISTRY_TABLES = ("runs", "curves", "evaluations", "run_segments", "robustness")
RUNS_DIR = "runs"
BUSY_TIMEOUT_S = 30.0
DEFAULT_STALE_AFTER_S = 600.0
REUSED_PID_AFTER = 6  # stale_afters of silence after which a live same-host pid is not the run's
FLOAT_TOL = 1e-9

RUN_KINDS = ("train", "attack")
RUN_STATUSES = ("running", "completed", "failed")
# What `ls` and `show` print in place of a stored status (Registry.shown_status).
SHOWN_STATUSES = ("stale", "paused")
# A resumable stop is stored as 'failed' with one of the runner's messages, which begin with these
# words ("paused at a checkpoint; ...", "stopped; waiting for --resume", "not started: ...").
PAUSED_MESSAGE_PREFIXES = ("paused", "stopped", "not started")


def is_paused(status: str, message: str | None) -> bool:
    """A 'failed' run that was stopped on purpose and resumes from its checkpoint."""
    return status == "failed" and str(message or "").startswith(PAUSED_MESSAGE_PREFIXES)
# Per-player PPO diagnostics, stored as curves on the iterations where that player learned
# (the README's metric table documents them).
# kl is the exact KL between the policies before and after the update, log_std the updated policy's
# mean log-std (trainer._policy_change); the adversary's is also given per perturbed part.
PLAYER_METRICS = ("policy_loss", "value_loss", "entropy", "approx_kl", "total_loss", "grad_norm", "kl", "log_std")
ADVERSARY_METRICS = ("adversary/log_std_obs", "adversary/log_std_action")
# attack/*: the mean |a_bar| of the adversary's state and action outputs (the fraction of kappa and
# eta it used) and the fraction of them above 0.95 (saturated), every iteration of a run whose
# budget of that kind is above 0.
ATTACK_METRICS = ("attack/obs_budget_used", "attack/action_budget_used",
                  "attack/obs_saturation", "attack/action_saturation")
CURVE_KINDS = ("train", "eval", "diverged") + tuple(f"{player}/{m}" for player in ("protagonist", "adversary")
                                        for m in PLAYER_METRICS) + ADVERSARY_METRICS + ATTACK_METRICS

# The fields that make two evaluations "the same measurement".  make_eval_id,
# put_evaluation and has_evaluation all derive the id from exactly these, so a
# spec planned by the CLI and the row written after the rollout agree.
EVAL_IDENTITY = (
    "run_id",
    "attack",
    "eta",
    "kappa",
    "attacker",
    "mass_scale",
    "damping_scale",
    "episodes",
    "deterministic",
    "backend",
)
# Identity fields added after evaluations were stored: left out of the id (and stored as NULL) at
# the value every older row had, so that no stored evaluation id changes.
EVAL_OMITTED_AT = {"threat": "multiplicative", "attacker_mode": "sample", "artifact": None}
_EVAL_REQUIRED = ("run_id", "attack", "episodes", "deterministic", "backend")
# Absent or None means nominal: no attack budget, unperturbed dynamics.
_EVAL_FLOAT_DEFAULTS = {"eta": 0.0, "kappa": 0.0, "mass_scale": 1.0, "damping_scale": 1.0}

_RUN_COLUMNS = (
    "run_id", "kind", "task", "method", "eta", "kappa", "seed", "status", "parent",
    "config_json", "config_hash", "code_version", "packages_json", "device", "host",
    "pid", "heartbeat", "created", "updated", "steps_done", "num_timesteps", "message",
)
_EVAL_COLUMNS = (
    "eval_id", "run_id", "task", "method", "train_eta", "train_kappa", "seed",
    "attack", "eta", "kappa", "attacker", "mass_scale", "damping_scale", "episodes",
    "deterministic", "backend", "returns_json", "mean", "std", "created",
    "code_version", "device", "diverged", "threat", "attacker_mode", "artifact",
)
_ROBUSTNESS_COLUMNS = (
    "run_id", "task", "method", "train_eta", "train_kappa", "seed", "eta", "kappa", "threat", "portfolio",
    "version", "scale", "worst_attack", "worst_mean", "cvar10", "members_json", "episodes", "code_version",
    "device", "created",
)
_ROBUSTNESS_KEY = ("run_id", "eta", "kappa", "threat", "portfolio", "episodes")
_ROBUSTNESS_FLOAT_COLUMNS = {"train_eta", "train_kappa", "eta", "kappa", "worst_mean", "cvar10", "created"}
_EVAL_FLOAT_COLUMNS = {"train_eta", "train_kappa", "eta", "kappa", "mass_scale", "damping_scale",
                       "mean", "std", "created"}
_RUN_FLOAT_COLUMNS = {"eta", "kappa", "heartbeat", "created", "updated"}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    run_id        TEXT PRIMARY KEY,
    kind          TEXT NOT NULL,
    task          TEXT,
    method        TEXT,
    eta           REAL,
    kappa         REAL,
    seed          INTEGER,
    status        TEXT NOT NULL,
    parent        TEXT,
    config_json   TEXT,
    config_hash   TEXT,
    code_version  TEXT,
    packages_json TEXT,
    device        TEXT,
    host          TEXT,
    pid           INTEGER,
    heartbeat     REAL,
    created       REAL,
    updated       REAL,
    steps_done    INTEGER,
    num_timesteps INTEGER,
    message       TEXT
);
CREATE INDEX IF NOT EXISTS runs_by_cell ON runs (task, method, kind);
CREATE INDEX IF NOT EXISTS runs_by_parent ON runs (parent);
CREATE TABLE IF NOT EXISTS curves (
    run_id TEXT NOT NULL,
    step   INTEGER NOT NULL,
    kind   TEXT NOT NULL,
    value  REAL,
    PRIMARY KEY (run_id, step, kind)
);
CREATE TABLE IF NOT EXISTS evaluations (
    eval_id       TEXT PRIMARY KEY,
    run_id        TEXT NOT NULL,
    task          TEXT,
    method        TEXT,
    train_eta     REAL,
    train_kappa   REAL,
    seed          INTEGER,
    attack        TEXT,
    eta           REAL,
    kappa         REAL,
    attacker      TEXT,
    mass_scale    REAL,
    damping_scale REAL,
    episodes      INTEGER,
    deterministic INTEGER,
    backend       TEXT,
    returns_json  TEXT,
    mean          REAL,
    std           REAL,
    created       REAL,
    code_version  TEXT,
    device        TEXT,
    diverged      INTEGER,
    threat        TEXT,
    attacker_mode TEXT,
    artifact      TEXT
);
CREATE INDEX IF NOT EXISTS evaluations_by_run ON evaluations (run_id);
CREATE TABLE IF NOT EXISTS run_segments (
    run_id       TEXT NOT NULL,
    from_step    INTEGER NOT NULL,
    code_version TEXT,
    device       TEXT,
    host         TEXT,
    started      REAL NOT NULL,
    seeds        TEXT
);
CREATE INDEX IF NOT EXISTS run_segments_by_run ON run_segments (run_id);
CREATE INDEX IF NOT EXISTS evaluations_by_cell ON evaluations (task, method, attack);
CREATE TABLE IF NOT EXISTS robustness (
    run_id       TEXT NOT NULL,
    task         TEXT,
    method       TEXT,
    train_eta    REAL,
    train_kappa  REAL,
    seed         INTEGER,
    eta          REAL NOT NULL,
    kappa        REAL NOT NULL,
    threat       TEXT NOT NULL,
    portfolio    TEXT NOT NULL,
    version      TEXT,
    scale        TEXT,
    worst_attack TEXT,
    worst_mean   REAL,
    cvar10       REAL,
    members_json TEXT NOT NULL,
    episodes     INTEGER NOT NULL,
    code_version TEXT,
    device       TEXT,
    created      REAL,
    PRIMARY KEY (run_id, eta, kappa, threat, portfolio, episodes)
);
CREATE INDEX IF NOT EXISTS robustness_by_cell ON robustness (task, method);
"""


class RegistryError(Exception):
    """Base class of every error this module raises on purpose (one-line messages)."""


class RunNotFoundError(RegistryError):
    """No run matches the given id (or the given prefix is ambiguous)."""


class RunBusyError(RegistryError):
    """Another live process holds the run (status 'running', fresh heartbeat)."""


# --------------------------------------------------------------------------- ids


def default_root() -> Path:
    """The results directory: ``$ASABENCH_RESULTS`` if set and non-empty, else ``./results``.

    Returned as an absolute path (relative to the current directory at call time)
    so that messages and child processes see the same location.
    """
    env = os.environ.get("ASABENCH_RESULTS", "").strip()
    return Path(env or "results").expanduser().resolve()


def _json_default(obj: Any) -> Any:
    # Resolved configs sometimes carry numpy scalars, Paths or dataclasses; they
    # must hash like their plain-Python equivalents.
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj, key=lambda v: json.dumps(v, sort_keys=True, default=_json_default))
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if hasattr(obj, "tolist"):  # numpy arrays and numpy scalars
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    raise TypeError(f"value of type {type(obj).__name__} is not JSON-serialisable: {obj!r}")


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: equal values give equal text (and hashes)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# Keys added after runs were stored, left out of the hash at the value those runs used, so that
# their ids (and the registries that hold them) stay valid.
HASH_OMITTED_AT = {"entropy_estimator": "gaussian", "victim_action": "sample", "adversary_head_reduction": "mean"}


def identifying(config: dict) -> dict:
    """The config as hashes see it: keys of HASH_OMITTED_AT left out at their old value."""
    return {k: v for k, v in dict(config).items() if not (k in HASH_OMITTED_AT and v == HASH_OMITTED_AT[k])}


def _without_seed(resolved_config: dict) -> dict:
    return {k: v for k, v in identifying(resolved_config).items() if k != "seed"}


def config_hash(resolved_config: dict) -> str:
    """First 12 hex chars of sha256 over the canonical JSON of the config, top-level 'seed' dropped.

    Runs that differ only by seed share a config hash (they are replicas of one cell).
    """
    return _sha256(canonical_json(_without_seed(resolved_config)))[:12]


def _slug(value: Any, maxlen: int = 32) -> str:
    text = re.sub(r"[^a-z0-9]+", "-", str(value).lower()).strip("-")
    return text[:maxlen].strip("-")


def _name_of(value: Any) -> Any:
    if isinstance(value, dict):
        for key in ("name", "task", "env", "id"):
            if key in value:
                return value[key]
        return None
    return value


def group_of(run_id: str) -> str:
    """The prefix the seeds of one cell share: a run id without its ``-s<seed>`` suffix."""
    return run_id.rsplit("-s", 1)[0]


def _seed_order(run_id: str) -> tuple[str, int]:
    tail = run_id.rsplit("-s", 1)[-1]
    return group_of(run_id), int(tail) if tail.isdigit() else -1


def make_run_id(kind: str, resolved_config: dict, seed: int) -> str:
    """A stable run id ``<task>-<method>-<hash10>-s<seed>`` (lowercase, ``[a-z0-9-]`` only).

    ``task`` comes from ``resolved_config['env']`` (a string, or a dict with a 'name'),
    ``method`` from ``resolved_config['method']``; either falls back to ``kind``.
    The hash covers ``kind`` and the config without its top-level 'seed' key, so the
    seeds of one cell share the prefix ``<task>-<method>-<hash10>`` (which
    :meth:`Registry.resolve_group` accepts); the seed is the suffix.  Pass plain
    Python values: a numpy float32 hashes as its exact float value.
    """
    if kind not in RUN_KINDS:
        raise ValueError(f"run kind must be one of {RUN_KINDS}, got {kind!r}")
    seed = int(seed)
    cfg = dict(resolved_config)
    digest = _sha256(canonical_json({"kind": kind, "config": _without_seed(cfg)}))
    task = _slug(_name_of(cfg.get("env")) or "") or kind
    method = _slug(_name_of(cfg.get("method")) or "") or kind
    return f"{task}-{method}-{digest[:10]}-s{seed}"


def _norm_float(value: Any) -> float:
    # 12 significant digits: 0.1+0.2 and 0.3 must name the same evaluation;
    # "+ 0.0" folds -0.0 into 0.0.
    x = float(value)
    if not math.isfinite(x):
        return x
    return float(f"{x:.12g}") + 0.0


def eval_identity(spec: dict) -> dict:
    """The normalised identifying fields of an evaluation spec (see ``EVAL_IDENTITY``).

    Required: run_id, attack, episodes, deterministic, backend.  eta and kappa
    default to 0.0, mass_scale and damping_scale to 1.0, attacker to None.
    Floats are rounded to 12 significant digits, episodes made int, deterministic bool.
    """
    missing = [k for k in _EVAL_REQUIRED if spec.get(k) is None]
    if missing:
        raise RegistryError(f"evaluation spec lacks {', '.join(missing)} (needed to identify it)")
    ident: dict[str, Any] = {
        "run_id": str(spec["run_id"]),
        "attack": str(spec["attack"]),
        "attacker": None if spec.get("attacker") is None else str(spec["attacker"]),
        "episodes": int(spec["episodes"]),
        "deterministic": bool(spec["deterministic"]),
        "backend": str(spec["backend"]),
    }
    for key, default in _EVAL_FLOAT_DEFAULTS.items():
        value = spec.get(key)
        ident[key] = _norm_float(default if value is None else value)
    for key, default in EVAL_OMITTED_AT.items():  # only where not the old default: old ids stay
        value = spec.get(key)
        if value is not None and value != default:
            ident[key] = str(value)
    return ident


def make_eval_id(spec: dict) -> str:
    """A stable evaluation id ``<attack>-<hash16>`` from the canonical JSON of ``eval_identity(spec)``.

    Keys of ``spec`` outside ``EVAL_IDENTITY`` do not affect the id.
    """
    ident = eval_identity(spec)
    return f"{_slug(ident['attack']) or 'eval'}-{_sha256(canonical_json(ident))[:16]}"


# ---------------------------------------------------------------------- helpers


def _pid_alive(pid: int | None) -> bool:
    if pid is None or int(pid) <= 0:
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    except OSError:
        return True  # cannot tell; assume alive rather than steal the run
    return True


def _one_line(text: Any) -> str:
    return " ".join(str(text).split())


def _float_eq_sql(column: str) -> str:
    return f"abs({column} - ?) < {FLOAT_TOL!r}"


def _loads(text: str | None) -> Any:
    return None if text is None else json.loads(text)


# --------------------------------------------------------------------- registry


@functools.lru_cache(maxsize=1)
def _schema_columns() -> dict[str, set[str]]:
    """Each registry table's columns, as this version's schema creates them."""
    conn = sqlite3.connect(":memory:")
    try:
        conn.executescript(_SCHEMA)
        return {t: {r[1] for r in conn.execute(f"PRAGMA table_info({t})")} for t in REGISTRY_TABLES}
    finally:
        conn.close()


class Registry:
    """The results registry of one results directory.

    ``Registry(root)`` creates ``root``, ``root/runs`` and ``root/registry.sqlite``
    as needed.  ``stale_after`` (seconds) is how old a heartbeat may be before a
    'running' run counts as abandoned.  The object holds no open connection.
    """

    def __init__(self, root: str | Path | None = None, *, stale_after: float = DEFAULT_STALE_AFTER_S):
        self.root = Path(root).expanduser() if root is not None else default_root()
        self.db_path = self.root / DB_NAME
        self.stale_after = float(stale_after)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RegistryError(f"cannot create results directory {self.root}: {_one_line(exc)}") from None
        self._refuse_an_emptied_index()
        self._init_db()  # first, so that a folder holding some other database gains nothing
        try:
            self.runs_root.mkdir(exist_ok=True)
        except OSError as exc:
            raise RegistryError(f"cannot create results directory {self.runs_root}: {_one_line(exc)}") from None

    def _refuse_an_emptied_index(self) -> None:
        """A zero-byte registry.sqlite beside run folders is a truncated index, not a new one: SQLite
        would take it as an empty database and a fresh schema would hide every stored run (issue 44)."""
        try:
            empty = self.db_path.is_file() and self.db_path.stat().st_size == 0
        except OSError:
            return
        if not empty:
            return
        runs = sorted(d.name for d in self.runs_root.iterdir() if (d / "description.json").is_file()) \
            if self.runs_root.is_dir() else []
        if runs:
            raise RegistryError(f"registry {self.db_path} is empty (0 bytes) but {self.runs_root} holds {len(runs)} "
                                "run folder(s): the index was truncated; restore it from a copy (the run folders "
                                "keep their checkpoints and description.json, not their curves or evaluations), "
                                "or move it aside to start a fresh index")

    def __repr__(self) -> str:
        return f"Registry({str(self.root)!r})"

    @property
    def runs_root(self) -> Path:
        """``root/runs``: the parent of every run folder."""
        return self.root / RUNS_DIR

    def run_dir(self, run_id: str) -> Path:
        """``root/runs/<run_id>`` (not created here)."""
        if not run_id or "/" in run_id or "\\" in run_id or run_id in (".", ".."):
            raise ValueError(f"not a valid run id for a folder name: {run_id!r}")
        return self.runs_root / run_id

    # -- connections -------------------------------------------------------

    def _db_error(self, exc: BaseException) -> RegistryError:
        msg = _one_line(exc)
        if isinstance(exc, sqlite3.OperationalError) and "locked" in msg:
            hint = f"still locked after {BUSY_TIMEOUT_S:.0f} s by another process"
        elif isinstance(exc, sqlite3.DatabaseError) and not isinstance(exc, sqlite3.OperationalError):
            hint = "corrupt or not an SQLite database; move it aside to start a fresh registry"
        else:
            hint = "SQLite error"
        return RegistryError(f"registry {self.db_path}: {hint} ({msg})")

    @contextlib.contextmanager
    def _connect(self) -> Iterator[sqlite3.Connection]:
        # One connection per operation: nothing survives a fork or crosses threads.
        try:
            conn = sqlite3.connect(str(self.db_path), timeout=BUSY_TIMEOUT_S, isolation_level=None)
        except sqlite3.Error as exc:
            raise self._db_error(exc) from None
        try:
            conn.row_factory = sqlite3.Row
            conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
            yield conn
        except sqlite3.Error as exc:
            raise self._db_error(exc) from None
        finally:
            conn.close()

    @contextlib.contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        with self._connect() as conn:
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield conn
            except BaseException:
                conn.execute("ROLLBACK")
                raise
            conn.execute("COMMIT")

    def _init_db(self) -> None:
        with self._connect() as conn:
            self._refuse_foreign(conn)  # before WAL: switching the journal mode writes to the file
            self._ensure_wal(conn)
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            if version == SCHEMA_VERSION:
                return
            conn.execute("BEGIN IMMEDIATE")
            try:
                # Re-read under the lock: a concurrent opener may have just created it.
                version = conn.execute("PRAGMA user_version").fetchone()[0]
                if version > SCHEMA_VERSION:
                    raise RegistryError(
                        f"registry {self.db_path} has schema version {version}, newer than this "
                        f"asabench understands ({SCHEMA_VERSION}); upgrade asabench"
                    )
                if version < SCHEMA_VERSION:
                    for statement in _SCHEMA.split(";"):
                        if statement.strip():
                            conn.execute(statement)
                    if 0 < version < 2:
                        # Before schema 2 a run kept only its latest claimer's code version and
                        # device; that is all there is to say who trained it, so a later resume
                        # elsewhere still shows as a second stretch.
                        conn.execute("INSERT INTO run_segments (run_id, from_step, code_version, device, host, started) "
                                     "SELECT run_id, 0, code_version, device, host, COALESCE(created, 0) FROM runs "
                                     "WHERE run_id NOT IN (SELECT run_id FROM run_segments)")
                    columns = {r[1] for r in conn.execute("PRAGMA table_info(evaluations)")}
                    if "diverged" not in columns:
                        # Before schema 3 nobody counted diverged episodes: NULL says "not counted",
                        # which is not the same as 0.
                        conn.execute("ALTER TABLE evaluations ADD COLUMN diverged INTEGER")
                    columns = {r[1] for r in conn.execute("PRAGMA table_info(run_segments)")}
                    if "seeds" not in columns:
                        # Before schema 4 the seed group went unrecorded: NULL says "not recorded".
                        conn.execute("ALTER TABLE run_segments ADD COLUMN seeds TEXT")
                    columns = {r[1] for r in conn.execute("PRAGMA table_info(evaluations)")}
                    for col in EVAL_OMITTED_AT:
                        # Before schema 5 every evaluation had the defaults, which NULL stands for.
                        if col not in columns:
                            conn.execute(f"ALTER TABLE evaluations ADD COLUMN {col} TEXT")
                    conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            except BaseException:
                conn.execute("ROLLBACK")
                raise
            conn.execute("COMMIT")

    def _refuse_foreign(self, conn: sqlite3.Connection) -> None:
        if conn.execute("PRAGMA user_version").fetchone()[0] != 0:
            return
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        foreign = sorted(t for t in tables - set(REGISTRY_TABLES) if not t.startswith("sqlite_"))
        ours = _schema_columns()
        # A table of ours by name but not by columns: someone else's `runs`, say.
        foreign += sorted(f"{t} (without column(s) {', '.join(sorted(ours[t] - cols))})"
                          for t in tables & set(REGISTRY_TABLES)
                          if not (cols := {r[1] for r in conn.execute(f"PRAGMA table_info({t})")}) >= ours[t])
        if foreign:
            raise RegistryError(f"{self.db_path} is an SQLite database but not an asabench registry (it holds "
                                f"table(s) {', '.join(foreign)}); pass --results DIR of a registry, or a new folder")

    def _ensure_wal(self, conn: sqlite3.Connection) -> None:
        # Setting WAL needs an exclusive lock; skip it when already set so that opening a busy
        # registry does not queue behind writers. SQLite often answers a journal-mode change that
        # meets another opener's lock at once, without its busy handler ("database is locked"),
        # or returns the old mode unchanged; processes opening one fresh registry retry here.
        deadline = time.monotonic() + BUSY_TIMEOUT_S
        delay = 0.002
        while True:
            try:
                if str(conn.execute("PRAGMA journal_mode").fetchone()[0]).lower() == "wal":
                    return
                mode = str(conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]).lower()
                if mode == "wal":
                    return
                if time.monotonic() > deadline:
                    raise RegistryError(f"registry {self.db_path}: could not switch it to WAL journal mode "
                                        f"in {BUSY_TIMEOUT_S:.0f} s (it stays '{mode}')")
            except sqlite3.OperationalError as exc:
                if "locked" not in str(exc) or time.monotonic() > deadline:
                    raise
            time.sleep(delay)
            delay = min(2 * delay, 0.1)

    def integrity_check(self) -> str:
        """SQLite's ``PRAGMA integrity_check``: 'ok' for a healthy file, else the problems found."""
        with self._connect() as conn:
            rows = conn.execute("PRAGMA integrity_check").fetchall()
        return "; ".join(str(r[0]) for r in rows)

    # -- runs --------------------------------------------------------------

    def claim_run(
        self,
        run_id: str,
        *,
        kind: str,
        task: str,
        method: str,
        eta: float | None,
        kappa: float | None,
        seed: int,
        config: dict,
        code_version: str | None,
        packages: Any,
        device: str | None,
        num_timesteps: int | None,
        parent: str | None = None,
        force: bool = False,
    ) -> str:
        """Mark ``run_id`` as being run by this process; say how to proceed.

        Returns

        * ``'new'``: no row existed; one was created with status 'running' and
          steps_done 0.  Also returned for ``force=True`` on any run not held by a
          live process (completed, failed or stale): the row is reset to running
          with steps_done 0 and the given config, and the caller must train from
          scratch.  Its curves and evaluations are deleted from the registry;
          nothing on disk is, clearing old checkpoints is the caller's decision.
        * ``'resume'``: the row was 'failed' or a stale 'running'; it is now
          'running' under this process (steps_done kept) and the caller should
          continue from its latest checkpoint.  Evaluations of the run (as
          protagonist or attacker) are deleted: they were of an unfinished policy.
        * ``'completed'``: already completed and ``force`` is False; nothing changed,
          the caller should skip the run.

        Raises :class:`RunBusyError` if the run is 'running' under a live process
        (even with ``force``), and :class:`RegistryError` if the stored config
        hash differs from ``config``'s (the same id must mean the same config)
        unless ``force``.

        A 'running' row is stale when it was claimed on this host by a pid that no
        longer exists (or whose heartbeat is older than ``REUSED_PID_AFTER`` times
        ``self.stale_after``: the pid was reused), or on another host and its heartbeat
        is older than ``self.stale_after`` seconds (a pid of another host cannot be asked).
        The whole check-and-set is one IMMEDIATE transaction, so of two processes
        claiming at once exactly one wins.
        """
        if kind not in RUN_KINDS:
            raise ValueError(f"run kind must be one of {RUN_KINDS}, got {kind!r}")
        now = time.time()
        host = socket.gethostname()
        pid = os.getpid()
        chash = config_hash(config)
        fields = {
            "kind": kind,
            "task": task,
            "method": method,
            "eta": None if eta is None else float(eta),
            "kappa": None if kappa is None else float(kappa),
            "seed": int(seed),
            "parent": parent,
            "config_json": canonical_json(config),
            "config_hash": chash,
            "code_version": code_version,
            "packages_json": canonical_json(packages),
            "device": device,
            "host": host,
            "pid": pid,
            "heartbeat": now,
            "updated": now,
            "num_timesteps": None if num_timesteps is None else int(num_timesteps),
            "status": "running",
            "message": None,
        }
        with self._write() as conn:
            row = conn.execute("SELECT * FROM runs WHERE run_id = ?", (run_id,)).fetchone()
            if row is None:
                fields.update(run_id=run_id, created=now, steps_done=0)
                cols = ", ".join(fields)
                conn.execute(f"INSERT INTO runs ({cols}) VALUES ({', '.join('?' * len(fields))})",
                             tuple(fields.values()))
                self._add_segment(conn, run_id, 0, fields)
                return "new"

            status = row["status"]
            if status == "running" and not self._is_stale(row, now, host):
                age = now - (row["heartbeat"] or 0.0)
                why = ("that process is alive on this host" if row["host"] == host
                       else f"last heartbeat {age:.0f} s ago; stale after {self.stale_after:.0f} s")
                raise RunBusyError(f"run '{run_id}' is running under pid {row['pid']} on host {row['host']} ({why})")
            if not force and row["config_hash"] not in (None, chash):
                raise RegistryError(
                    f"run '{run_id}' was registered with config hash {row['config_hash']}, "
                    f"but this config hashes to {chash}; same id must mean same config (use force to reset)"
                )
            if status == "completed" and not force:
                return "completed"

            if force:
                fields["steps_done"] = 0
                outcome = "new"
                conn.execute("DELETE FROM run_segments WHERE run_id = ?", (run_id,))
                # the curves describe the training being thrown away
                conn.execute("DELETE FROM curves WHERE run_id = ?", (run_id,))
            else:
                outcome = "resume"
            # Evaluations are of a finished policy; the one about to be (re)trained replaces it.
            self._drop_evaluations(conn, run_id)
            sets = ", ".join(f"{k} = ?" for k in fields)
            conn.execute(f"UPDATE runs SET {sets} WHERE run_id = ?", (*fields.values(), run_id))
            self._add_segment(conn, run_id, int(row["steps_done"] or 0) if outcome == "resume" else 0, fields)
            return outcome

    @staticmethod
    def _add_segment(conn: sqlite3.Connection, run_id: str, from_step: int, fields: dict) -> None:
        # The runs row keeps only the latest claimer's code version and device; a run resumed
        # elsewhere (another card, a newer commit) must still say who trained which steps.
        last = conn.execute("SELECT rowid, from_step FROM run_segments WHERE run_id = ? ORDER BY rowid DESC LIMIT 1",
                            (run_id,)).fetchone()
        if last is not None and int(last["from_step"]) == int(from_step):
            # The last claim got no further (refused for want of --resume, a busy seed, a crash
            # before its first checkpoint): nothing it trained survives, so this claim replaces it.
            conn.execute("UPDATE run_segments SET code_version = ?, device = ?, host = ?, started = ?, seeds = NULL "
                         "WHERE rowid = ?",
                         (fields["code_version"], fields["device"], fields["host"], fields["heartbeat"], last["rowid"]))
            return
        conn.execute("INSERT INTO run_segments (run_id, from_step, code_version, device, host, started) "
                     "VALUES (?, ?, ?, ?, ?, ?)",
                     (run_id, int(from_step), fields["code_version"], fields["device"], fields["host"],
                      fields["heartbeat"]))

    def segments(self, run_id: str) -> list[dict]:
        """Each stretch of the run's training, oldest first: from_step, code_version, device, host,
        started, seeds.

        A run trained in one go has one segment; each resume adds one that starts where it
        resumed. A run from before schema 2 starts with one segment from its runs row. `seeds`
        ("0,1,2") are the seeds trained in one program with it, which its numbers depend on
        bit for bit; None where not recorded (before schema 4, or a claim that never trained).
        """
        with self._connect() as conn:
            rows = conn.execute("SELECT from_step, code_version, device, host, started, seeds FROM run_segments "
                                "WHERE run_id = ? ORDER BY rowid", (run_id,)).fetchall()
        return [dict(r) for r in rows]

    def restart_segment(self, run_id: str, from_step: int, seeds: list[int] | None = None) -> None:
        """Say where the latest claim really resumed training (the checkpoint all seeds share,
        which may be earlier than the steps recorded) and which seeds train with it; stretches it
        overwrote are dropped."""
        group = None if seeds is None else ",".join(str(int(x)) for x in seeds)
        with self._write() as conn:
            last = conn.execute("SELECT rowid FROM run_segments WHERE run_id = ? ORDER BY rowid DESC LIMIT 1",
                                (run_id,)).fetchone()
            if last is None:
                return
            conn.execute("UPDATE run_segments SET from_step = ?, seeds = ? WHERE rowid = ?",
                         (int(from_step), group, last["rowid"]))
            conn.execute("DELETE FROM run_segments WHERE run_id = ? AND rowid < ? AND from_step >= ?",
                         (run_id, last["rowid"], int(from_step)))

    def shown_status(self, run: dict) -> str:
        """The status a person should read: 'stale' for a 'running' row whose process is gone (its
        next claim resumes it), 'paused' for a run stopped on purpose, else the stored status."""
        if run["status"] == "running" and self._is_stale(run, time.time(), socket.gethostname()):
            return "stale"
        return "paused" if is_paused(run["status"], run.get("message")) else run["status"]

    def _is_stale(self, row: sqlite3.Row | dict, now: float, host: str) -> bool:
        heartbeat = row["heartbeat"]
        age = float("inf") if heartbeat is None else now - float(heartbeat)
        if row["host"] == host:
            # The pid answers for itself, since a first compile can outlast stale_after; but after
            # REUSED_PID_AFTER stale_afters of silence a live pid is taken for a reused one.
            return not _pid_alive(row["pid"]) or age > REUSED_PID_AFTER * self.stale_after
        return age > self.stale_after

    def _update_run(self, run_id: str, sets: dict) -> None:
        with self._write() as conn:
            cur = conn.execute(
                f"UPDATE runs SET {', '.join(f'{k} = ?' for k in sets)} WHERE run_id = ?",
                (*sets.values(), run_id),
            )
            if cur.rowcount == 0:
                raise self._not_found(conn, run_id)

    def heartbeat(self, run_id: str, steps_done: int) -> None:
        """Record progress and prove liveness (call well within ``stale_after``).

        Does not check ownership, so a child process of the claimer may call it.
        """
        now = time.time()
        self._update_run(run_id, {"heartbeat": now, "updated": now, "steps_done": int(steps_done)})

    def touch(self, run_id: str) -> None:
        """Prove liveness between checkpoints (steps_done stays the step a resume starts from)."""
        now = time.time()
        self._update_run(run_id, {"heartbeat": now, "updated": now})

    def complete_run(self, run_id: str, steps_done: int) -> None:
        """Mark the run completed (clears any earlier failure message)."""
        now = time.time()
        self._update_run(run_id, {"status": "completed", "heartbeat": now, "updated": now,
                                  "steps_done": int(steps_done), "message": None})

    def reset_run(self, run_id: str, message: str) -> bool:
        """Forget what a run trained: status 'failed' with ``message``, steps_done 0, its segments,
        curves and evaluations (as protagonist or attacker) deleted, so that its next claim trains it
        from scratch. For an attacker whose victim was retrained. A run held by a live process is
        left alone (returns False)."""
        now = time.time()
        host = socket.gethostname()
        with self._write() as conn:
            row = conn.execute("SELECT * FROM runs WHERE run_id = ?", (run_id,)).fetchone()
            if row is None:
                raise RunNotFoundError(f"no run '{_one_line(run_id)}' in registry {self.root}")
            if row["status"] == "running" and not self._is_stale(row, now, host):
                return False
            conn.execute("UPDATE runs SET status = 'failed', steps_done = 0, message = ?, updated = ? WHERE run_id = ?",
                         (str(message), now, run_id))
            for table in ("run_segments", "curves"):
                conn.execute(f"DELETE FROM {table} WHERE run_id = ?", (run_id,))
            self._drop_evaluations(conn, run_id)
        return True

    @staticmethod
    def _drop_evaluations(conn: sqlite3.Connection, run_id: str) -> None:
        """Every evaluation of the run's policy: as the protagonist evaluated, or as the attacker;
        and the portfolio verdicts made of them (of the run, or of the victim an attacker attacked)."""
        conn.execute("DELETE FROM evaluations WHERE run_id = ? OR attacker = ?", (run_id, run_id))
        conn.execute("DELETE FROM robustness WHERE run_id = ? OR run_id IN "
                     "(SELECT parent FROM runs WHERE run_id = ? AND parent IS NOT NULL)", (run_id, run_id))

    def fail_run(self, run_id: str, message: str) -> None:
        """Mark the run failed with a message (e.g. the exception's one-line summary).

        A failed run is resumed by the next ``claim_run``.
        """
        now = time.time()
        self._update_run(run_id, {"status": "failed", "updated": now, "message": str(message)})

    @staticmethod
    def _run_dict(row: sqlite3.Row) -> dict:
        out = dict(row)
        out["config"] = _loads(out.pop("config_json"))
        out["packages"] = _loads(out.pop("packages_json"))
        return out

    def _not_found(self, conn: sqlite3.Connection, run_id: str, matches: Sequence[str] = (),
                   kind: str | None = None) -> RunNotFoundError:
        # Asked for an attacker, the valid answers are the attack runs, not the protagonists.
        sql, args = ("SELECT run_id FROM runs ORDER BY run_id", ()) if kind is None else (
            "SELECT run_id FROM runs WHERE kind = ? ORDER BY run_id", (kind,))
        known = [r[0] for r in conn.execute(sql, args).fetchall()]
        shown = ", ".join(known[:10]) if known else "none"
        if len(known) > 10:
            shown += f" (and {len(known) - 10} more)"
        what = {"train": "training run", "attack": "attacker run"}.get(kind, "run")
        runs = what + "s"
        if not run_id.strip():  # a prefix of every id: an unset shell variable, most likely
            return RunNotFoundError(f"the run id is empty; known {runs} in registry {self.root}: {shown}")
        if matches:
            more = f" (and {len(matches) - 10} more)" if len(matches) > 10 else ""
            groups = sorted({group_of(m) for m in matches})
            return RunNotFoundError(f"run id '{_one_line(run_id)}' is ambiguous in registry {self.root}: it matches "
                                    f"{len(matches)} runs of {len(groups)} configs: {', '.join(list(matches)[:10])}{more}")
        msg = f"no {what} '{_one_line(run_id)}' in registry {self.root}; known {runs}: {shown}"
        # Ids share long prefixes (task-method-), so only a near-typo is suggested: of a whole id, or
        # of a prefix as long as the one typed (the README recommends prefixes).
        cut = sorted({k[:len(run_id)] for k in known} - set(known))
        suggestions = list(dict.fromkeys(difflib.get_close_matches(run_id, known, n=3, cutoff=0.9)
                                         + difflib.get_close_matches(run_id, cut, n=3, cutoff=0.9)))[:3]
        if suggestions:
            msg += f"; did you mean {', '.join(suggestions)}"
        return RunNotFoundError(msg)

    def get_run(self, run_id: str, kind: str | None = None) -> dict:
        """The run's row as a dict, with 'config' and 'packages' parsed from JSON.

        ``run_id`` may be a unique prefix of a stored id (matched case-insensitively
        if no exact match), among the runs of ``kind`` if given (attackers share their
        victim's ``<task>-<method>`` prefix) and among all runs if none of ``kind``
        matches.  Raises :class:`RunNotFoundError` otherwise.
        """
        with self._connect() as conn:
            row = conn.execute("SELECT * FROM runs WHERE run_id = ?", (run_id,)).fetchone()
            if row is not None:
                return self._run_dict(row)
            rows = self._prefix_matches(conn, run_id, kind)
            if kind is not None and not rows:
                # none of that kind: match every kind, so that the caller can say what the prefix names
                rows = self._prefix_matches(conn, run_id)
            if len(rows) == 1 and run_id:
                return self._run_dict(conn.execute("SELECT * FROM runs WHERE run_id = ?", (rows[0],)).fetchone())
            raise self._not_found(conn, run_id, rows if run_id else (), kind=kind if not rows else None)

    @staticmethod
    def _prefix_matches(conn: sqlite3.Connection, prefix: str, kind: str | None = None) -> list[str]:
        """Ids starting with `prefix` (case-insensitively), of `kind` if given, in seed order within each config."""
        escaped = prefix.lower().replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
        sql, args = "SELECT run_id FROM runs WHERE lower(run_id) LIKE ? ESCAPE '\\'", [escaped + "%"]
        if kind is not None:
            sql, args = sql + " AND kind = ?", args + [kind]
        rows = [r[0] for r in conn.execute(sql, args).fetchall()]
        return sorted(rows, key=_seed_order)

    def resolve_group(self, run_id: str, kind: str | None = None) -> list[str]:
        """An exact id or a unique prefix -> [that run]; a prefix that only the seeds of one config
        share -> their ids, in seed order. Otherwise RunNotFoundError (ambiguous or unknown).
        Prefixes match among the runs of `kind` if given."""
        try:
            return [self.get_run(run_id, kind)["run_id"]]
        except RunNotFoundError:
            with self._connect() as conn:
                rows = self._prefix_matches(conn, run_id, kind) or self._prefix_matches(conn, run_id)
            if run_id and rows and len({group_of(r) for r in rows}) == 1:
                return rows
            raise

    def find_runs(
        self,
        kind: str | None = None,
        task: str | None = None,
        method: str | None = None,
        eta: float | None = None,
        kappa: float | None = None,
        seed: int | None = None,
        status: str | None = None,
        parent: str | None = None,
    ) -> list[dict]:
        """Runs matching every filter given (None means any), oldest first.

        eta and kappa match within 1e-9.  Rows come as in :meth:`get_run`.
        """
        filters = dict(kind=kind, task=task, method=method, eta=eta, kappa=kappa,
                       seed=seed, status=status, parent=parent)
        where, params = self._where(filters, _RUN_FLOAT_COLUMNS)
        with self._connect() as conn:
            rows = conn.execute(f"SELECT * FROM runs{where} ORDER BY created, run_id", params).fetchall()
        return [self._run_dict(r) for r in rows]

    @staticmethod
    def _where(filters: dict, float_columns: Iterable[str]) -> tuple[str, list]:
        clauses, params = [], []
        for key, value in filters.items():
            if value is None:
                continue
            if key in float_columns:
                clauses.append(_float_eq_sql(key))
                params.append(float(value))
            else:
                clauses.append(f"{key} = ?")
                params.append(int(value) if isinstance(value, bool) else value)
        return (" WHERE " + " AND ".join(clauses) if clauses else ""), params

    # -- curves ------------------------------------------------------------

    def add_curve(self, run_id: str, kind: str, points: Iterable[tuple[int, float]]) -> None:
        """Store (step, value) points of one of the run's curves (a kind in CURVE_KINDS).

        Points already stored at the same step are replaced, so re-writing them
        after a resume is harmless.  All points go in one transaction.
        """
        if kind not in CURVE_KINDS:
            raise ValueError(f"curve kind must be one of {CURVE_KINDS}, got {kind!r}")
        rows = [(run_id, int(step), kind, float(value)) for step, value in points]
        if not rows:
            return
        with self._write() as conn:
            conn.executemany(
                "INSERT OR REPLACE INTO curves (run_id, step, kind, value) VALUES (?, ?, ?, ?)", rows
            )

    def get_curve(self, run_id: str, kind: str) -> list[tuple[int, float]]:
        """The run's stored curve of the given kind as (step, value) pairs, by step."""
        with self._connect() as conn:
            rows = conn.execute(
                "SELECT step, value FROM curves WHERE run_id = ? AND kind = ? ORDER BY step", (run_id, kind)
            ).fetchall()
        return [(int(r[0]), r[1]) for r in rows]

    # -- evaluations -------------------------------------------------------

    def put_evaluation(self, row: dict) -> str:
        """Store one evaluation (replacing one with the same id); return its eval_id.

        ``row`` holds the identity fields (see :func:`eval_identity`), ``returns``
        (every per-episode return; or ``returns_json``), and optionally eval_id,
        code_version, device, created and diverged (how many episodes ended in a
        diverged simulation; None: not counted).  task, method, train_eta, train_kappa and
        seed are copied from the protagonist run when not given (the run must then
        exist).  ``mean`` and ``std`` are always computed from the returns
        (population std, ddof=0) so a stored row is never inconsistent; passed
        values are ignored.  Identity fields are stored normalised, as hashed.
        """
        ident = eval_identity(row)
        eval_id = row.get("eval_id") or make_eval_id(row)
        if "returns" in row and row["returns"] is not None:
            returns = [float(x) for x in row["returns"]]
        elif row.get("returns_json") is not None:
            returns = [float(x) for x in json.loads(row["returns_json"])]
        else:
            raise RegistryError(f"evaluation {eval_id} has no 'returns' (per-episode returns are required)")
        if returns:
            mean = math.fsum(returns) / len(returns)
            std = math.sqrt(math.fsum((x - mean) ** 2 for x in returns) / len(returns))
        else:
            mean = std = float("nan")

        diverged = row.get("diverged")
        if diverged is not None:
            diverged = int(diverged)
            if not 0 <= diverged <= len(returns):
                raise RegistryError(f"evaluation {eval_id}: diverged={diverged} episodes, but it has "
                                    f"{len(returns)} returns")

        record: dict[str, Any] = dict(ident)
        record.update(
            eval_id=eval_id,
            deterministic=int(ident["deterministic"]),
            returns_json=json.dumps(returns),
            mean=mean,
            std=std,
            created=float(row.get("created") or time.time()),
            code_version=row.get("code_version"),
            device=row.get("device"),
            diverged=diverged,
        )
        for key in EVAL_OMITTED_AT:  # NULL at the default, as rows from before schema 5
            record[key] = ident.get(key)
        copied = ("task", "method", "train_eta", "train_kappa", "seed")
        for key in copied:
            record[key] = row.get(key)
        with self._write() as conn:
            if any(record[k] is None for k in copied):
                run = conn.execute(
                    "SELECT task, method, eta, kappa, seed FROM runs WHERE run_id = ?", (ident["run_id"],)
                ).fetchone()
                if run is None:
                    raise self._not_found(conn, ident["run_id"])
                for key, src in zip(copied, ("task", "method", "eta", "kappa", "seed")):
                    if record[key] is None:
                        record[key] = run[src]
            values = [record[c] for c in _EVAL_COLUMNS]
            conn.execute(
                f"INSERT OR REPLACE INTO evaluations ({', '.join(_EVAL_COLUMNS)}) "
                f"VALUES ({', '.join('?' * len(_EVAL_COLUMNS))})",
                values,
            )
        return eval_id

    @staticmethod
    def _eval_dict(row: sqlite3.Row) -> dict:
        out = dict(row)
        out["returns"] = _loads(out.pop("returns_json"))
        out["deterministic"] = None if out["deterministic"] is None else bool(out["deterministic"])
        for key, default in EVAL_OMITTED_AT.items():  # NULL: the default (rows from before schema 5)
            if out.get(key) is None:
                out[key] = default
        return out

    def get_evaluation(self, eval_id: str) -> dict | None:
        """The stored evaluation (with 'returns' parsed into a list), or None."""
        with self._connect() as conn:
            row = conn.execute("SELECT * FROM evaluations WHERE eval_id = ?", (eval_id,)).fetchone()
        return None if row is None else self._eval_dict(row)

    def has_evaluation(self, spec: dict) -> bool:
        """Whether an evaluation with the same identity as ``spec`` is stored."""
        eval_id = spec.get("eval_id") or make_eval_id(spec)
        with self._connect() as conn:
            row = conn.execute("SELECT 1 FROM evaluations WHERE eval_id = ?", (eval_id,)).fetchone()
        return row is not None

    def find_evaluations(self, **filters: Any) -> list[dict]:
        """Evaluations matching every ``column=value`` filter (None means any), oldest first.

        Any column of the evaluations table except returns_json may be used; REAL
        columns match within 1e-9.  Unknown columns raise TypeError.
        """
        unknown = sorted(set(filters) - set(_EVAL_COLUMNS) | ({"returns_json"} & set(filters)))
        if unknown:
            raise TypeError(f"find_evaluations got unknown filter(s): {', '.join(unknown)}")
        where, params = self._where(filters, _EVAL_FLOAT_COLUMNS)
        with self._connect() as conn:
            rows = conn.execute(
                f"SELECT * FROM evaluations{where} ORDER BY created, eval_id", params
            ).fetchall()
        return [self._eval_dict(r) for r in rows]

    # -- frames ------------------------------------------------------------

    def _frame(self, sql: str) -> "pd.DataFrame":
        import pandas as pd

        with self._connect() as conn:
            return pd.read_sql_query(sql, conn)

    def is_empty(self) -> bool:
        """No runs and no evaluations (curves and segments belong to runs)."""
        with self._connect() as conn:
            return not conn.execute("SELECT EXISTS (SELECT 1 FROM runs) OR EXISTS (SELECT 1 FROM evaluations)").fetchone()[0]

    def runs_frame(self) -> "pd.DataFrame":
        """All runs, one row each, with the table's columns (config_json left as text)."""
        return self._frame(f"SELECT {', '.join(_RUN_COLUMNS)} FROM runs ORDER BY created, run_id")

    def segments_frame(self) -> "pd.DataFrame":
        """Every run segment (see :meth:`segments`): run_id, from_step, code_version, device, host, started, seeds."""
        return self._frame("SELECT run_id, from_step, code_version, device, host, started, seeds FROM run_segments "
                           "ORDER BY run_id, rowid")

    def curves_frame(self) -> "pd.DataFrame":
        """Every curve point: run_id, step, kind, value, plus task, method, eta, kappa, seed, parent of its run.

        Points of runs missing from the runs table keep NaN/None in the run columns.
        """
        return self._frame(
            "SELECT c.run_id, c.step, c.kind, c.value, r.task, r.method, r.eta, r.kappa, r.seed, r.parent "
            "FROM curves c LEFT JOIN runs r ON r.run_id = c.run_id ORDER BY c.run_id, c.kind, c.step"
        )

    def evaluations_frame(self) -> "pd.DataFrame":
        """All evaluations; 'returns' is a list column (returns_json dropped), deterministic is bool."""
        df = self._frame(f"SELECT {', '.join(_EVAL_COLUMNS)} FROM evaluations ORDER BY created, eval_id")
        import pandas as pd

        returns = pd.Series([json.loads(t) if t is not None else None for t in df["returns_json"]],
                            index=df.index, dtype=object)
        df.insert(df.columns.get_loc("returns_json"), "returns", returns)
        df = df.drop(columns=["returns_json"])
        df["deterministic"] = df["deterministic"].astype(bool)
        for key, default in EVAL_OMITTED_AT.items():  # NULL: the default (rows from before schema 5)
            if default is not None:
                df[key] = df[key].fillna(default)
        return df

    # -- robustness (the attack portfolio's verdicts) -------------------------------------------

    def put_robustness(self, row: dict) -> None:
        """Store one protagonist run's portfolio verdict at one budget and threat model (replacing
        the row of the same run, budget, threat, portfolio hash and episode count).

        ``row`` holds run_id, eta, kappa, threat, portfolio (the definition's hash), version,
        scale, worst_attack, worst_mean, cvar10, members (a dict, stored as canonical JSON: per
        member its mean, returns and eval_id, or why it is absent), episodes, and optionally
        code_version, device, created. task, method, train_eta, train_kappa and seed are copied from
        the run when not given."""
        missing = [k for k in ("run_id", "eta", "kappa", "threat", "portfolio", "episodes") if row.get(k) is None]
        if missing or row.get("members") is None and row.get("members_json") is None:
            raise RegistryError(f"robustness row lacks {', '.join(missing or ['members'])}")
        members = row["members"] if row.get("members") is not None else json.loads(row["members_json"])
        record: dict[str, Any] = {c: row.get(c) for c in _ROBUSTNESS_COLUMNS}
        record.update(eta=_norm_float(row["eta"]), kappa=_norm_float(row["kappa"]), episodes=int(row["episodes"]),
                      # in the caller's order (the portfolio's), not sorted: a reader lists the members as run
                      members_json=json.dumps(members, separators=(",", ":"), default=_json_default),
                      created=float(row.get("created") or time.time()))
        for key in ("worst_mean", "cvar10"):
            if record[key] is not None:
                record[key] = float(record[key])
        copied = ("task", "method", "train_eta", "train_kappa", "seed")
        with self._write() as conn:
            if any(record[k] is None for k in copied):
                run = conn.execute("SELECT task, method, eta, kappa, seed FROM runs WHERE run_id = ?",
                                   (record["run_id"],)).fetchone()
                if run is None:
                    raise self._not_found(conn, record["run_id"])
                for key, src in zip(copied, ("task", "method", "eta", "kappa", "seed")):
                    if record[key] is None:
                        record[key] = run[src]
            conn.execute(f"INSERT OR REPLACE INTO robustness ({', '.join(_ROBUSTNESS_COLUMNS)}) "
                         f"VALUES ({', '.join('?' * len(_ROBUSTNESS_COLUMNS))})",
                         [record[c] for c in _ROBUSTNESS_COLUMNS])

    @staticmethod
    def _robustness_dict(row: sqlite3.Row) -> dict:
        out = dict(row)
        out["members"] = _loads(out.pop("members_json"))
        return out

    def find_robustness(self, **filters: Any) -> list[dict]:
        """Robustness rows matching every ``column=value`` filter (None means any), oldest first,
        with 'members' parsed. REAL columns match within 1e-9; unknown columns raise TypeError."""
        unknown = sorted(set(filters) - set(_ROBUSTNESS_COLUMNS) | ({"members_json"} & set(filters)))
        if unknown:
            raise TypeError(f"find_robustness got unknown filter(s): {', '.join(unknown)}")
        where, params = self._where(filters, _ROBUSTNESS_FLOAT_COLUMNS)
        with self._connect() as conn:
            rows = conn.execute(f"SELECT * FROM robustness{where} ORDER BY created, run_id", params).fetchall()
        return [self._robustness_dict(r) for r in rows]

    def get_robustness(self, run_id: str, eta: float, kappa: float, threat: str, portfolio: str,
                       episodes: int) -> dict | None:
        """The stored verdict of one run, budget, threat model, portfolio hash and episode count, or None."""
        rows = self.find_robustness(run_id=run_id, eta=eta, kappa=kappa, threat=threat, portfolio=portfolio,
                                    episodes=int(episodes))
        return rows[-1] if rows else None

    def robustness_frame(self) -> "pd.DataFrame":
        """Every robustness row; 'members' is a dict column (members_json dropped)."""
        df = self._frame(f"SELECT {', '.join(_ROBUSTNESS_COLUMNS)} FROM robustness ORDER BY created, run_id")
        import pandas as pd

        members = pd.Series([json.loads(t) for t in df["members_json"]], index=df.index, dtype=object)
        df.insert(df.columns.get_loc("members_json"), "members", members)
        return df.drop(columns=["members_json"])
