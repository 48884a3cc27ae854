"""Quality verdicts stored in SQLite (WAL) under the data directory: every verdict with its reasons."""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

_SCHEMA = """
CREATE TABLE IF NOT EXISTS verdicts (
    id        INTEGER PRIMARY KEY AUTOINCREMENT,
    item_id   TEXT NOT NULL,
    kind      TEXT NOT NULL,
    batch     TEXT,
    passed    INTEGER NOT NULL,
    reasons   TEXT NOT NULL,
    metrics   TEXT NOT NULL,
    extra     TEXT NOT NULL DEFAULT '{}',
    stamp_ns  INTEGER NOT NULL
)"""


@dataclass
class StoredVerdict:
    id: int
    item_id: str
    kind: str
    batch: str | None
    passed: bool
    reasons: list[str]
    metrics: dict[str, float]
    extra: dict[str, Any]
    stamp_ns: int


class VerdictStore:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None, timeout=10.0)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute(_SCHEMA)
        self._db.execute("CREATE INDEX IF NOT EXISTS verdicts_batch ON verdicts(batch)")

    def add(self, item_id: str, kind: str, passed: bool, reasons: list[str], metrics: dict[str, float],
            batch: str | None = None, extra: dict[str, Any] | None = None) -> int:
        with self._lock:
            cur = self._db.execute(
                "INSERT INTO verdicts(item_id, kind, batch, passed, reasons, metrics, extra, stamp_ns) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (item_id, kind, batch, int(passed), json.dumps(reasons), json.dumps(metrics),
                 json.dumps(extra or {}), time.time_ns()))
            return int(cur.lastrowid)

    def list(self, batch: str | None = None, kind: str | None = None) -> list[StoredVerdict]:
        where, args = [], []
        if batch is not None:
            where.append("batch=?")
            args.append(batch)
        if kind is not None:
            where.append("kind=?")
            args.append(kind)
        sql = "SELECT * FROM verdicts" + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY id"
        with self._lock:
            rows = self._db.execute(sql, args).fetchall()
        return [StoredVerdict(r[0], r[1], r[2], r[3], bool(r[4]), json.loads(r[5]), json.loads(r[6]),
                              json.loads(r[7]), r[8]) for r in rows]

    def batches(self) -> list[str]:
        with self._lock:
            return [r[0] for r in self._db.execute(
                "SELECT DISTINCT batch FROM verdicts WHERE batch IS NOT NULL ORDER BY batch").fetchall()]

    def close(self) -> None:
        with self._lock:
            self._db.close()
