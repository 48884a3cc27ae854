"""Persistence of the learning service: a SQLite index and files under one directory.

Layout under ``root``::

    learning.db                      SQLite (WAL, synchronous=FULL): tables demonstrations, models
    demos/d000001.npz                one trial per file, the demonstration format (demos.py)
    models/<model_id>/v0001.npz      every version of every model, the model format (model_io.py)

Write order makes a crash at any point harmless: the file is written atomically (temp file, fsync,
rename) first, then its row is committed. A file without a row (crash between the two) is ignored; a
row is never committed without its file. Models are versioned, never overwritten.
"""

from __future__ import annotations

import json
import re
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from services.learning.demos import DemonstrationSet, load_demonstrations, save_demonstrations
from services.learning.model_io import LearnedModel, load_model, save_model
from shared.errors import NotFound, ValidationFailed

_SCHEMA = """
CREATE TABLE IF NOT EXISTS demonstrations (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    task TEXT NOT NULL,
    subject TEXT NOT NULL,
    channels TEXT NOT NULL,
    n_samples INTEGER NOT NULL,
    rate_hz REAL,
    path TEXT NOT NULL,
    created_ns INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS demonstrations_task ON demonstrations(task);
CREATE TABLE IF NOT EXISTS models (
    model_id TEXT NOT NULL,
    version INTEGER NOT NULL,
    task TEXT NOT NULL,
    path TEXT NOT NULL,
    n_components INTEGER NOT NULL,
    demo_ids TEXT NOT NULL,
    created_ns INTEGER NOT NULL,
    PRIMARY KEY (model_id, version)
);
"""

_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


@dataclass(frozen=True)
class DemoRow:
    id: int
    task: str
    subject: str
    channels: list[str]
    n_samples: int
    rate_hz: float | None
    path: Path


@dataclass(frozen=True)
class ModelRow:
    model_id: str
    version: int
    task: str
    path: Path
    n_components: int
    demo_ids: list[int]
    created_ns: int


def check_id(name: str, what: str = "model_id") -> str:
    if not _ID.match(name or ""):
        raise ValidationFailed(f"expected a {what} of 1-64 letters, digits, '_', '-' or '.', got {name!r}")
    return name


class LearningStore:
    """Thread-safe store of demonstrations and model versions (one connection, one lock)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        (self.root / "demos").mkdir(parents=True, exist_ok=True)
        (self.root / "models").mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._db = sqlite3.connect(self.root / "learning.db", check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # ------------------------------------------------------------------------------ demonstrations

    def add_demonstration(self, demo: DemonstrationSet) -> DemoRow:
        """Store a one-trial set; returns its row."""
        if len(demo) != 1:
            raise ValidationFailed(f"expected one trial per stored demonstration, got {len(demo)}")
        check_id(demo.task, "task name")
        with self._lock:
            (next_id,) = self._db.execute("SELECT COALESCE(MAX(id), 0) + 1 FROM demonstrations").fetchone()
            seq = self._db.execute("SELECT seq FROM sqlite_sequence WHERE name='demonstrations'").fetchone()
            next_id = max(next_id, (seq[0] + 1) if seq else 1)
            rel = Path("demos") / f"d{next_id:06d}.npz"
            save_demonstrations(demo, self.root / rel)
            self._db.execute(
                "INSERT INTO demonstrations (id, task, subject, channels, n_samples, rate_hz, path, created_ns) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (next_id, demo.task, demo.subjects[0], json.dumps(demo.channels), demo.n_samples, demo.rate_of(0),
                 str(rel), time.time_ns()))
            return self.demonstration(next_id)

    def _demo_row(self, r: tuple) -> DemoRow:
        return DemoRow(int(r[0]), r[1], r[2], json.loads(r[3]), int(r[4]), r[5], self.root / r[6])

    def demonstration(self, demo_id: int) -> DemoRow:
        with self._lock:
            r = self._db.execute("SELECT id, task, subject, channels, n_samples, rate_hz, path FROM demonstrations "
                                 "WHERE id = ?", (int(demo_id),)).fetchone()
        if r is None:
            raise NotFound(f"no demonstration {demo_id}", demo_id=int(demo_id))
        return self._demo_row(r)

    def demonstrations(self, task: str | None = None) -> list[DemoRow]:
        q = "SELECT id, task, subject, channels, n_samples, rate_hz, path FROM demonstrations"
        with self._lock:
            rows = (self._db.execute(q + " WHERE task = ? ORDER BY id", (task,)) if task is not None
                    else self._db.execute(q + " ORDER BY id")).fetchall()
        return [self._demo_row(r) for r in rows]

    def load_demonstrations(self, rows: list[DemoRow]) -> DemonstrationSet:
        """One set from several stored trials (they must share channels)."""
        if not rows:
            raise ValidationFailed("expected at least one demonstration")
        out = load_demonstrations(rows[0].path)
        for r in rows[1:]:
            nxt = load_demonstrations(r.path)
            if nxt.channels != out.channels:
                raise ValidationFailed(f"demonstration {r.id} has channels {nxt.channels}, expected {out.channels}")
            out = out.extend(nxt)
        out.meta["demo_ids"] = [r.id for r in rows]
        return out

    # ------------------------------------------------------------------------------ models

    def save_model(self, model_id: str, task: str, model: LearnedModel, demo_ids: list[int]) -> ModelRow:
        """Write a new version of ``model_id``."""
        check_id(model_id)
        with self._lock:
            (version,) = self._db.execute("SELECT COALESCE(MAX(version), 0) + 1 FROM models WHERE model_id = ?",
                                          (model_id,)).fetchone()
            rel = Path("models") / model_id / f"v{version:04d}.npz"
            save_model(model, self.root / rel)
            now = time.time_ns()
            self._db.execute("INSERT INTO models (model_id, version, task, path, n_components, demo_ids, created_ns) "
                             "VALUES (?, ?, ?, ?, ?, ?, ?)",
                             (model_id, version, task, str(rel), model.gmm.n_components, json.dumps(demo_ids), now))
        return ModelRow(model_id, int(version), task, self.root / rel, model.gmm.n_components, demo_ids, now)

    def _model_row(self, r: tuple) -> ModelRow:
        return ModelRow(r[0], int(r[1]), r[2], self.root / r[3], int(r[4]), json.loads(r[5]), int(r[6]))

    def model_row(self, model_id: str, version: int | None = None) -> ModelRow:
        q = "SELECT model_id, version, task, path, n_components, demo_ids, created_ns FROM models WHERE model_id = ?"
        with self._lock:
            if version is None:
                r = self._db.execute(q + " ORDER BY version DESC LIMIT 1", (model_id,)).fetchone()
            else:
                r = self._db.execute(q + " AND version = ?", (model_id, int(version))).fetchone()
        if r is None:
            what = f"model {model_id!r}" + (f" version {version}" if version is not None else "")
            raise NotFound(f"no {what}; see list_models", model_id=model_id)
        return self._model_row(r)

    def latest_models(self, task: str | None = None) -> list[ModelRow]:
        q = ("SELECT m.model_id, m.version, m.task, m.path, m.n_components, m.demo_ids, m.created_ns FROM models m "
             "JOIN (SELECT model_id, MAX(version) v FROM models GROUP BY model_id) l "
             "ON m.model_id = l.model_id AND m.version = l.v")
        with self._lock:
            rows = (self._db.execute(q + " WHERE m.task = ? ORDER BY m.model_id", (task,)) if task is not None
                    else self._db.execute(q + " ORDER BY m.model_id")).fetchall()
        return [self._model_row(r) for r in rows]

    def load_model(self, row: ModelRow) -> LearnedModel:
        return load_model(row.path)
