"""A sweep's results in its output folder: ``results.jsonl``, ``results.csv``, ``sweep.json``."""

from __future__ import annotations

import csv
import json
import logging
import os
from pathlib import Path
from typing import TextIO

import numpy as np

from tdarc_hil.base.errors import SweepError
from tdarc_hil.studies.sweep.spec import (
    RESULTS_CSV,
    RESULTS_JSONL,
    SWEEP_JSON,
    Record,
    Run,
    SweepSpec,
)

log = logging.getLogger(__name__)


def _csv_value(v: object) -> object:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return v


class ResultStore:
    """The results of a sweep in its output folder; appends one run at a time.

    ``results.jsonl`` is the record of truth: opening a store reads it (a torn last line,
    from a sweep killed while writing, is skipped), then rewrites ``results.csv`` from the
    records of this spec so that both agree before new runs are appended to both.
    """

    def __init__(self, out: Path, spec: SweepSpec):
        self.out = out
        self.spec = spec
        self._check_owner()
        self.records: dict[str, Record] = {}
        self.torn = 0
        self._read()
        wanted = {r.key for r in spec.runs}
        self.records = {k: r for k, r in self.records.items() if k in wanted}
        self.columns = ["index", "key", "status", *spec.param_names, *spec.metric_columns,
                        "wall_s", "worker", "error"]
        self._index = {r.key: r.index for r in spec.runs}
        self._opened = False
        self._closed = False

    def open(self) -> None:
        """Create the folder if need be and open both files for appending."""
        out = self.out
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise SweepError(f"--out {out}: cannot create the folder: {err.strerror}") from err
        try:
            self._jsonl: TextIO = (out / RESULTS_JSONL).open("a", encoding="utf-8")
            if self._jsonl.tell() > 0 and not _ends_with_newline(out / RESULTS_JSONL):
                self._jsonl.write("\n")  # a torn last line stays alone on its line
            self._csv_file: TextIO = (out / RESULTS_CSV).open("w", encoding="utf-8",
                                                               newline="")
        except OSError as err:
            raise SweepError(f"--out {out}: cannot write the results: {err.strerror}") from err
        self._write_csv(self._csv_file)
        self._csv = csv.writer(self._csv_file)
        self._opened = True

    def _write_csv(self, f: TextIO) -> None:
        """The header and every record of this spec, in the spec's order."""
        w = csv.writer(f)
        w.writerow(self.columns)
        for run in self.spec.runs:
            if run.key in self.records:
                w.writerow(self._row(self.records[run.key]))
        f.flush()

    def _check_owner(self) -> None:
        meta = self.out / SWEEP_JSON
        if not meta.is_file():
            if self.out.is_dir() and any(self.out.iterdir()):
                raise SweepError(f"--out {self.out} holds files but no sweep ({SWEEP_JSON}):"
                                 " give an empty or a new folder")
            return
        try:
            name = json.loads(meta.read_text()).get("spec", {}).get("name")
        except (OSError, ValueError, AttributeError):
            return
        if name is not None and name != self.spec.name:
            raise SweepError(f"--out {self.out} holds the results of sweep {name!r}, not"
                             f" {self.spec.name!r}: give another --out")

    def _read(self) -> None:
        path = self.out / RESULTS_JSONL
        if not path.is_file():
            return
        with path.open(encoding="utf-8") as f:
            for raw in f:
                line = raw.strip()
                if not line:
                    continue
                try:
                    rec = json.loads(line)
                except ValueError:
                    self.torn += 1
                    continue
                if isinstance(rec, dict) and isinstance(rec.get("key"), str):
                    self.records[rec["key"]] = rec  # a later record of a run wins
        if self.torn:
            log.warning("%s: skipped %d unreadable line(s) (a sweep stopped while writing);"
                        " those runs are done again", path, self.torn)

    def pending(self, retry_failed: bool = False) -> list[Run]:
        """The runs still to do: not recorded, or recorded as failed with ``retry_failed``."""
        out = []
        for run in self.spec.runs:
            rec = self.records.get(run.key)
            if rec is None or (retry_failed and rec.get("status") != "ok"):
                out.append(run)
        return out

    def _row(self, rec: Record) -> list[object]:
        flat: dict[str, object] = {"index": self._index.get(rec["key"], ""), "key": rec["key"],
                                   "status": rec.get("status"), "wall_s": rec.get("wall_s"),
                                   "worker": rec.get("worker"), "error": rec.get("error")}
        flat.update(rec.get("params", {}))
        flat.update(rec.get("metrics", {}))
        return [_csv_value(flat.get(c)) for c in self.columns]

    def add(self, rec: Record) -> None:
        """Append one finished run to both files, flushed, so that a crash keeps it."""
        self.records[rec["key"]] = rec
        self._jsonl.write(json.dumps(rec, allow_nan=False, default=json_default) + "\n")
        self._jsonl.flush()
        self._csv.writerow(self._row(rec))
        self._csv_file.flush()

    def ordered(self) -> list[Record]:
        """The records of this spec in the spec's order, each with its ``index``."""
        return [{**self.records[r.key], "index": r.index}
                for r in self.spec.runs if r.key in self.records]

    def close(self) -> None:
        if self._closed or not self._opened:
            return
        self._closed = True
        for f in (self._jsonl, self._csv_file):
            try:
                f.flush()
                os.fsync(f.fileno())
            finally:
                f.close()
        # the rows were appended as runs finished; leave them in the spec's order
        path = self.out / RESULTS_CSV
        tmp = path.with_suffix(".csv.tmp")
        with tmp.open("w", encoding="utf-8", newline="") as f:
            self._write_csv(f)
            os.fsync(f.fileno())
        tmp.replace(path)

    def __enter__(self) -> ResultStore:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _ends_with_newline(path: Path) -> bool:
    with path.open("rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1) == b"\n"


def json_default(obj: object) -> object:
    """``obj`` as JSON where it is a numpy scalar; TypeError otherwise."""
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def write_json(path: Path, obj: object) -> None:
    """Write ``obj`` to ``path`` as JSON, whole or not at all (through a temporary file)."""
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=False, default=json_default) + "\n")
    tmp.replace(path)
