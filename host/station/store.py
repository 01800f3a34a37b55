"""The results store: one run directory per unit run (the journal) and the SQLite database.

:class:`RunDir` writes every file of a run durably (see docs/RECORD.md for the layout): appends are
flushed and fsync'ed, whole files are replaced atomically. Its resume journal (``journal.jsonl``)
is the commit point of each captured pose and each finished step: a pose is captured iff its
``pose_captured`` line is in the journal; the CSV files are rebuilt from the journal on resume.

:class:`Store` is the SQLite database of units, batches, runs, steps, measurements, coefficient
sets and uploads. Every write is one transaction (a crash never leaves a half row).
"""
from __future__ import annotations

import csv
import io
import json
import os
import hashlib
import secrets
import sqlite3
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from host.errors import InputError
from host.station.record import (Attachment, RunRecord, fsync_dir, now_iso, sha256_file,
                                 write_json_atomic)

OBS_HEADER = ["pose", "omega_x_deg", "omega_z_deg", "target", "u", "v"]

_ATTACHMENT_FILES = {
    "config": ("config.yaml", "application/yaml"),
    "events": ("events.jsonl", "application/jsonl"),
    "journal": ("journal.jsonl", "application/jsonl"),
    "observations": ("observations.csv", "text/csv"),
    "holdout": ("holdout.csv", "text/csv"),
    "detections": ("detections.jsonl", "application/jsonl"),
    "frames_index": ("frames/index.csv", "text/csv"),
    "thermal": ("thermal.csv", "text/csv"),
    "reference": ("reference.csv", "text/csv"),
    "result": ("result.json", "application/json"),
    "residuals": ("residuals.csv", "text/csv"),
    "block": ("block.bin", "application/octet-stream"),
    "verification": ("verification.csv", "text/csv"),
}


#: longest id :func:`new_run_id` makes: the parameter block's run_id field (char[32],
#: firmware/PROTOCOL.md) holds it as it is
RUN_ID_MAX_CHARS = 32


def new_run_id(serial: str | None = None) -> str:
    """A new unit run's id, also its directory name: the UTC stamp, ``-``, the milliseconds (3
    digits) and 8 random hex digits, ``20261212T081743Z-123`` + ``1a2b3c4d`` (28 characters, at
    most ``RUN_ID_MAX_CHARS``: the unit's block stores it whole; no dot, so it is never taken for
    a file suffix). Ids sort by their start time to the millisecond (equal milliseconds: in random
    order); the random digits keep runs started in the same millisecond apart (and
    :meth:`RunDir.create` refuses an existing directory). ``serial`` is accepted for the callers
    but not part of the id: the record, the database and the block hold the serial."""
    now = datetime.now(timezone.utc)
    return f"{now:%Y%m%dT%H%M%SZ}-{now.microsecond // 1000:03d}{secrets.token_hex(4)}"


def _fsync_append(path: Path, text: str) -> None:
    new = not path.exists()
    with open(path, "a", encoding="utf-8", newline="") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    if new:
        fsync_dir(path.parent)


class RunDir:
    """One unit run's directory. Create with :meth:`create` or reopen with :meth:`open`."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.run_id = self.path.name

    # -- lifecycle
    @classmethod
    def create(cls, runs_dir: Path, run_id: str, config_text: str) -> "RunDir":
        path = Path(runs_dir) / run_id
        path.mkdir(parents=True, exist_ok=False)
        (path / "frames").mkdir()
        rd = cls(path)
        write_json_atomic(path / "config.yaml", config_text)
        fsync_dir(Path(runs_dir))
        return rd

    @classmethod
    def open(cls, runs_dir: Path, run_id: str) -> "RunDir":
        path = Path(runs_dir) / run_id
        if not (path / "record.json").is_file():
            raise InputError("no such run (no record.json)", path=str(path), value=run_id)
        return cls(path)

    def file(self, name: str) -> Path:
        return self.path / name

    # -- record
    def write_record(self, record: RunRecord) -> None:
        record.attachments = self.attachments()
        write_json_atomic(self.path / "record.json", record.to_json())

    def load_record(self) -> RunRecord:
        return RunRecord.model_validate_json((self.path / "record.json").read_text(encoding="utf-8"))

    def attachments(self) -> list[Attachment]:
        out = []
        for name, (rel, mime) in _ATTACHMENT_FILES.items():
            p = self.path / rel
            if p.is_file():
                out.append(Attachment(name=name, path=rel, sha256=sha256_file(p),
                                      size_bytes=p.stat().st_size, mime=mime))
        return out

    # -- journal (the commit points)
    def journal(self, kind: str, **data) -> None:
        _fsync_append(self.path / "journal.jsonl",
                      json.dumps({"kind": kind, "t": now_iso(), **data}, default=float) + "\n")

    def read_journal(self) -> list[dict]:
        p = self.path / "journal.jsonl"
        if not p.exists():
            return []
        out = []
        for line in p.read_text(encoding="utf-8").splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line torn by the crash: everything before it is committed
        return out

    def captured_poses(self) -> dict[int, dict]:
        """pose index -> its ``pose_captured`` journal entry (spots, kind)."""
        return {e["pose"]: e for e in self.read_journal() if e["kind"] == "pose_captured"}

    # -- per-pose data
    def save_frame(self, pose: int, frame, kind: str) -> str:
        """Write the frame's pixels losslessly (npz), fsync, index it. Returns the relative path."""
        rel = f"frames/{pose:04d}.npz" if kind != "reference" else f"frames/ref_{pose:04d}.npz"
        arrays = {}
        if frame.pixels is not None:
            arrays["full"] = np.asarray(frame.pixels, dtype=np.uint16)
        if frame.windows:
            arrays["windows"] = np.array([[w.col0, w.row0, w.width, w.height] for w in frame.windows],
                                         dtype=np.int32)
            for i, px in enumerate(frame.window_pixels):
                arrays[f"win_{i}"] = np.asarray(px, dtype=np.uint16)
        buf = io.BytesIO()
        np.savez_compressed(buf, frame_id=np.int64(frame.frame_id), **arrays)
        data = buf.getvalue()
        p = self.path / rel
        tmp = p.with_name(p.name + ".tmp")
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
        idx = self.path / "frames" / "index.csv"
        header = "" if idx.exists() else "pose,kind,file,sha256\n"
        _fsync_append(idx, header + f"{pose},{kind},{rel},{hashlib.sha256(data).hexdigest()}\n")
        return rel

    def append_detection(self, entry: dict) -> None:
        _fsync_append(self.path / "detections.jsonl", json.dumps(entry, default=float) + "\n")

    def append_obs(self, name: str, rows: list[tuple]) -> None:
        """Append observation rows (pose, omega_x_deg, omega_z_deg, target, u, v) to ``name``."""
        p = self.path / name
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        if not p.exists():
            w.writerow(OBS_HEADER)
        for r in rows:
            w.writerow([int(r[0]), repr(float(r[1])), repr(float(r[2])), int(r[3]),
                        repr(float(r[4])), repr(float(r[5]))])
        _fsync_append(p, buf.getvalue())

    def rewrite_obs_from_journal(self) -> None:
        """After a crash: rebuild observations.csv / holdout.csv from the committed journal only."""
        for name in ("observations.csv", "holdout.csv"):
            p = self.path / name
            if p.exists():
                p.unlink()
        for e in sorted(self.captured_poses().values(), key=lambda e: e["seq"]):
            if e.get("rows"):
                self.append_obs("holdout.csv" if e["set"] == "holdout" else "observations.csv",
                                e["rows"])

    def append_csv(self, name: str, header: list[str], rows: list[list]) -> None:
        p = self.path / name
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        if not p.exists():
            w.writerow(header)
        w.writerows(rows)
        _fsync_append(p, buf.getvalue())

    def write_bytes(self, name: str, data: bytes) -> None:
        p = self.path / name
        tmp = p.with_name(p.name + ".tmp")
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
        fsync_dir(self.path)

    def write_text(self, name: str, text: str) -> None:
        write_json_atomic(self.path / name, text)


# ==================================================================================================
_SCHEMA = """
CREATE TABLE IF NOT EXISTS units(serial TEXT PRIMARY KEY, first_seen TEXT NOT NULL, last_run_id TEXT);
CREATE TABLE IF NOT EXISTS batches(batch_id TEXT PRIMARY KEY, station_id TEXT, operator TEXT,
    sequence TEXT, config_sha256 TEXT, start_time TEXT, end_time TEXT, n_units INTEGER, n_pass INTEGER);
CREATE TABLE IF NOT EXISTS runs(run_id TEXT PRIMARY KEY, serial TEXT NOT NULL REFERENCES units(serial),
    batch_id TEXT, sequence TEXT NOT NULL, station_id TEXT, operator TEXT, config_sha256 TEXT,
    software_version TEXT, start_time TEXT, end_time TEXT, outcome TEXT, run_dir TEXT,
    failure_step TEXT, failure_message TEXT);
CREATE TABLE IF NOT EXISTS steps(run_id TEXT NOT NULL REFERENCES runs(run_id), idx INTEGER NOT NULL,
    name TEXT, outcome TEXT, start_time TEXT, end_time TEXT, attempts INTEGER, message TEXT,
    PRIMARY KEY(run_id, idx));
CREATE TABLE IF NOT EXISTS measurements(run_id TEXT NOT NULL, step_idx INTEGER NOT NULL, name TEXT,
    value REAL, units TEXT, low REAL, high REAL, marginal_low REAL, marginal_high REAL,
    marginal INTEGER, outcome TEXT);
CREATE INDEX IF NOT EXISTS measurements_run ON measurements(run_id);
CREATE TABLE IF NOT EXISTS coefficient_sets(id INTEGER PRIMARY KEY AUTOINCREMENT, run_id TEXT NOT NULL,
    serial TEXT NOT NULL, created TEXT, result_sha256 TEXT, mre_px REAL, result_json TEXT);
CREATE TABLE IF NOT EXISTS uploads(id INTEGER PRIMARY KEY AUTOINCREMENT, serial TEXT NOT NULL,
    run_id TEXT NOT NULL, coefficient_set_id INTEGER, block_sha256 TEXT, block_crc32 INTEGER,
    slot TEXT, sequence INTEGER, readback_equal INTEGER, committed INTEGER, time TEXT,
    station_id TEXT, operator TEXT);
"""


class Store:
    """The SQLite results database. Open once per process; every public write is one transaction."""

    def __init__(self, path: str | Path, readonly: bool = False):
        """``readonly`` (for readers such as `irhs history`): open an existing database without
        creating, migrating or writing anything; a file that is not a results database is an
        InputError naming it."""
        self.path = Path(path)
        if readonly:
            self.db = None
            try:
                self.db = sqlite3.connect(self.path.resolve().as_uri() + "?mode=ro", uri=True,
                                          timeout=30, isolation_level=None)
                self.db.execute("SELECT count(*) FROM sqlite_master").fetchone()
            except sqlite3.Error as exc:
                if self.db is not None:
                    self.db.close()
                raise InputError(f"not a readable results database: {exc}",
                                 path=str(self.path)) from exc
            self.db.row_factory = sqlite3.Row
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.db = sqlite3.connect(str(self.path), timeout=30, isolation_level=None)
        except sqlite3.Error as exc:
            raise InputError(f"cannot open the results database: {exc}", path=str(self.path)) from exc
        self.db.row_factory = sqlite3.Row
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")
        self.db.execute("PRAGMA foreign_keys=ON")
        self.db.executescript(_SCHEMA)

    def close(self):
        self.db.close()

    @contextmanager
    def tx(self):
        self.db.execute("BEGIN IMMEDIATE")
        try:
            yield self.db
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        else:
            self.db.execute("COMMIT")

    # -- writes
    def begin_batch(self, batch_id, station_id, operator, sequence, config_sha256, n_units):
        with self.tx() as db:
            db.execute("INSERT OR REPLACE INTO batches VALUES(?,?,?,?,?,?,?,?,?)",
                       (batch_id, station_id, operator, sequence, config_sha256, now_iso(), None,
                        n_units, None))

    def end_batch(self, batch_id, n_pass):
        with self.tx() as db:
            db.execute("UPDATE batches SET end_time=?, n_pass=? WHERE batch_id=?",
                       (now_iso(), n_pass, batch_id))

    def save_run(self, rec: RunRecord, run_dir: Path) -> None:
        """Insert or replace the run, its steps and measurements (one transaction)."""
        with self.tx() as db:
            db.execute("INSERT OR IGNORE INTO units VALUES(?,?,?)", (rec.dut_id, rec.start_time, None))
            db.execute("UPDATE units SET last_run_id=? WHERE serial=?", (rec.run_id, rec.dut_id))
            f = rec.failure
            db.execute("INSERT OR REPLACE INTO runs VALUES(?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                       (rec.run_id, rec.dut_id, rec.batch_id, rec.sequence, rec.station_id,
                        rec.operator, rec.config.sha256, rec.station_software_version,
                        rec.start_time, rec.end_time, rec.outcome.value if rec.outcome else None,
                        str(run_dir), f.step if f else None, f.message if f else None))
            db.execute("DELETE FROM steps WHERE run_id=?", (rec.run_id,))
            db.execute("DELETE FROM measurements WHERE run_id=?", (rec.run_id,))
            for i, s in enumerate(rec.steps):
                db.execute("INSERT INTO steps VALUES(?,?,?,?,?,?,?,?)",
                           (rec.run_id, i, s.name, s.outcome.value, s.start_time, s.end_time,
                            s.attempts, s.message))
                for m in s.measurements:
                    db.execute("INSERT INTO measurements VALUES(?,?,?,?,?,?,?,?,?,?,?)",
                               (rec.run_id, i, m.name, m.value, m.units, m.low, m.high,
                                m.marginal_low, m.marginal_high, int(m.marginal), m.outcome.value))

    def add_coefficient_set(self, run_id, serial, result_json: str, result_sha256, mre_px) -> int:
        """Store a run's uploadable result; returns its id. Idempotent per run: the same result
        stored again (a resumed run re-makes it from the same journal) keeps its row and id, so
        an upload recorded before the interruption still refers to it. Another result of the
        same run replaces the run's earlier sets, except those an upload refers to (what was
        written to a unit stays in the history)."""
        with self.tx() as db:
            last = db.execute("SELECT id, serial, result_sha256, result_json FROM coefficient_sets "
                              "WHERE run_id=? ORDER BY id DESC LIMIT 1", (run_id,)).fetchone()
            if last is not None and (last["serial"], last["result_sha256"], last["result_json"]) \
                    == (serial, result_sha256, result_json):
                return int(last["id"])
            db.execute("DELETE FROM coefficient_sets WHERE run_id=? AND id NOT IN (SELECT "
                       "coefficient_set_id FROM uploads WHERE coefficient_set_id IS NOT NULL)",
                       (run_id,))
            cur = db.execute("INSERT INTO coefficient_sets(run_id, serial, created, result_sha256, "
                             "mre_px, result_json) VALUES(?,?,?,?,?,?)",
                             (run_id, serial, now_iso(), result_sha256, mre_px, result_json))
            return int(cur.lastrowid)

    def add_upload(self, serial, run_id, coefficient_set_id, up, station_id, operator) -> int:
        with self.tx() as db:
            cur = db.execute("INSERT INTO uploads(serial, run_id, coefficient_set_id, block_sha256, "
                             "block_crc32, slot, sequence, readback_equal, committed, time, "
                             "station_id, operator) VALUES(?,?,?,?,?,?,?,?,?,?,?,?)",
                             (serial, run_id, coefficient_set_id, up.block_sha256, up.block_crc32,
                              up.slot, up.sequence, int(up.readback_equal), int(up.committed),
                              up.time, station_id, operator))
            return int(cur.lastrowid)

    # -- reads
    def _rows(self, sql: str, *args) -> list[sqlite3.Row]:
        return self.db.execute(sql, args).fetchall()

    def runs_of(self, serial: str) -> list[sqlite3.Row]:
        return self._rows("SELECT * FROM runs WHERE serial=? ORDER BY start_time", serial)

    def run(self, run_id: str) -> sqlite3.Row | None:
        return next(iter(self._rows("SELECT * FROM runs WHERE run_id=?", run_id)), None)

    def coefficient_sets_of(self, serial: str) -> list[sqlite3.Row]:
        return self._rows("SELECT id, run_id, serial, created, result_sha256, mre_px FROM "
                          "coefficient_sets WHERE serial=? ORDER BY id", serial)

    def coefficient_set(self, run_id: str) -> sqlite3.Row | None:
        return next(iter(self._rows("SELECT * FROM coefficient_sets WHERE run_id=? ORDER BY id DESC",
                                    run_id)), None)

    def uploads_of(self, serial: str) -> list[sqlite3.Row]:
        return self._rows("SELECT * FROM uploads WHERE serial=? ORDER BY id", serial)

    def batch_runs(self, batch_id: str) -> list[sqlite3.Row]:
        return self._rows("SELECT * FROM runs WHERE batch_id=? ORDER BY start_time", batch_id)

    def batch(self, batch_id: str) -> sqlite3.Row | None:
        return next(iter(self._rows("SELECT * FROM batches WHERE batch_id=?", batch_id)), None)

    def measurements(self, run_id: str) -> list[sqlite3.Row]:
        return self._rows("SELECT * FROM measurements WHERE run_id=? ORDER BY step_idx", run_id)

