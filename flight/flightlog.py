"""Per-drone flight log: Apache Parquet, one row per tick, units in the column names.

Rows are buffered column by column and written in row groups (``rows_per_group``), so memory
stays bounded however long the flight. The flight loop only appends values to the column
lists (a few microseconds a row); building the Arrow arrays, compressing and writing a row
group happen on the writer's own thread, so a flush never lands in a tick (it used to cost
~8 ms of CPU per drone, all drones in the same tick). ``first_group_rows`` staggers the
flushes of the drones of one process. The file's key-value metadata holds the drone id, the config
source and the policy hash at start; each row also carries the policy hash in use (it
changes on a hot-swap) and the tick's safety events (``failsafe``, ``reasons``,
``interventions``). Extra events (phase changes, swaps, refusals) go to a second table,
``<log>.events.parquet``, written on close.

Read a log with :func:`read_log` (a pyarrow Table) or any Parquet reader (pandas, polars,
DuckDB).
"""

from __future__ import annotations

import json
import math
import queue
import threading
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

_STRING_COLS = ("policy_sha256", "failsafe", "reasons", "interventions", "phase")
_INT_COLS = ("drone_id", "tick", "teammates_n", "feed_dropped", "person_gated",
             "teammates_gated")
_BOOL_COLS = ("policy_ok", "person_suspect")
_LIST_COLS = ("obs",)


def _type_for(name: str) -> pa.DataType:
    if name in _STRING_COLS:
        return pa.string()
    if name in _INT_COLS:
        return pa.int64()
    if name in _BOOL_COLS:
        return pa.bool_()
    if name in _LIST_COLS:
        return pa.list_(pa.float32())
    return pa.float64()


def events_path(path) -> Path:
    p = Path(path)
    return p.with_name(p.stem + ".events.parquet")


class FlightLogWriter:
    """Append tick rows (dicts with a fixed key set, fixed by the first row).

    ``append`` is cheap and never writes; when :attr:`due`, :meth:`flush` hands the full row
    group to a writer thread through a bounded queue (if the disk falls that far behind, rows are dropped and counted rather
    than the loop blocked). ``close`` drains the queue and writes the events table.
    """

    MAX_PENDING_GROUPS = 8

    def __init__(self, path, metadata: dict | None = None, rows_per_group: int = 600,
                 first_group_rows: int | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.metadata = {str(k): str(v) for k, v in (metadata or {}).items()}
        self.rows_per_group = int(rows_per_group)
        if self.rows_per_group < 1:
            raise ValueError("FlightLogWriter.rows_per_group must be >= 1")
        self._next_group = int(first_group_rows or self.rows_per_group)
        if not 1 <= self._next_group <= self.rows_per_group:
            raise ValueError("FlightLogWriter.first_group_rows must be in [1, rows_per_group]")
        self._names: tuple[str, ...] = ()
        self._cols: list[list] = []
        self._n = 0
        self._schema: pa.Schema | None = None
        self._writer: pq.ParquetWriter | None = None
        self._events: list[dict] = []
        self._queue: queue.Queue = queue.Queue(maxsize=self.MAX_PENDING_GROUPS)
        self._thread: threading.Thread | None = None
        self.rows_written = 0
        self.dropped = 0  # rows whose keys did not match the schema
        self.dropped_backlog = 0  # rows dropped because the writer thread fell behind
        self.write_errors = 0
        self.closed = False

    @property
    def buffered(self) -> int:
        """Rows appended but not yet handed to the writer thread."""
        return self._n

    def append(self, row: dict) -> None:
        if self.closed:
            return
        if self._schema is None:
            self._schema = pa.schema([(k, _type_for(k)) for k in row],
                                     metadata={"aircap." + k: v for k, v in self.metadata.items()})
            self._names = tuple(row)
            self._cols = [[] for _ in self._names]
        elif len(row) != len(self._names):
            self.dropped += 1
            return
        try:
            vals = [row[k] for k in self._names]
        except KeyError:
            self.dropped += 1
            return
        for col, v in zip(self._cols, vals):
            col.append(v)
        self._n += 1
        if self._n >= self._next_group + self.rows_per_group:  # nobody flushes: bound memory
            self.flush()

    @property
    def due(self) -> bool:
        """A row group is full: the caller should :meth:`flush` when it has time (the flight
        loop does it right after its tick, so the writer thread works while the loop sleeps).
        """
        return self._n >= self._next_group

    def event(self, t_s: float, kind: str, detail: str = "") -> None:
        """A discrete event (phase change, swap, refusal); bounded to 100k per flight."""
        if len(self._events) < 100_000:
            self._events.append({"t_s": float(t_s), "kind": str(kind), "detail": str(detail)})

    def flush(self) -> None:
        """Hand the buffered rows to the writer thread (returns at once)."""
        if not self._n or self._schema is None:
            return
        cols, n = self._cols, self._n
        self._cols, self._n = [[] for _ in self._names], 0
        self._next_group = self.rows_per_group
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="aircap-flightlog",
                                            daemon=True)
            self._thread.start()
        try:
            self._queue.put_nowait((cols, n))
        except queue.Full:
            self.dropped_backlog += n

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            try:
                self._write(*item)
            except Exception:  # noqa: BLE001 - OSError, ArrowInvalid: counted, flight goes on
                self.write_errors += 1

    def _write(self, cols: list[list], n: int) -> None:
        sch = self._schema
        arrays = [pa.array(c, type=sch.field(i).type) for i, c in enumerate(cols)]
        table = pa.Table.from_arrays(arrays, schema=sch)
        if self._writer is None:
            self._writer = pq.ParquetWriter(self.path, sch, compression="zstd")
        self._writer.write_table(table)
        self.rows_written += n

    def close(self) -> None:
        if self.closed:
            return
        self.flush()
        self.closed = True
        if self._thread is not None:
            self._queue.put(None)  # after every queued group: the thread writes them first
            self._thread.join()
            self._thread = None
        if self._writer is not None:
            self._writer.close()
        ev = pa.table(
            {
                "t_s": pa.array([e["t_s"] for e in self._events], pa.float64()),
                "kind": pa.array([e["kind"] for e in self._events], pa.string()),
                "detail": pa.array([e["detail"] for e in self._events], pa.string()),
            }
        )
        pq.write_table(ev, events_path(self.path))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_log(path) -> pa.Table:
    """The tick table of a flight log (ValueError naming the file if it is not one)."""
    try:
        t = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as e:
        raise ValueError(f"{path}: not a readable Parquet flight log ({e})") from None
    if "t_s" not in t.column_names or "pos_e_m" not in t.column_names:
        raise ValueError(f"{path}: not an aircap flight log (no t_s / pos_e_m columns)")
    return t


def read_events(path) -> pa.Table | None:
    p = events_path(path)
    return pq.read_table(p) if p.exists() else None


def log_metadata(path) -> dict:
    md = pq.read_schema(path).metadata or {}
    out = {}
    for k, v in md.items():
        k = k.decode()
        if k.startswith("aircap."):
            out[k[len("aircap."):]] = v.decode()
    return out


def summary(table: pa.Table) -> dict:
    """Quick figures of one log (used by `aircap plot --summary` and the demo)."""
    d = table.to_pydict()
    n = len(d["t_s"])
    fs = [f for f in d.get("failsafe", []) if f != "none"]
    person_d = [math.dist((e, nn), (pe, pn)) for e, nn, pe, pn in
                zip(d["pos_e_m"], d["pos_n_m"], d["person_e_m"], d["person_n_m"])
                if all(math.isfinite(x) for x in (e, nn, pe, pn))]
    return {
        "rows": n,
        "duration_s": (d["t_s"][-1] - d["t_s"][0]) if n else 0.0,
        "failsafe_ticks": len(fs),
        "interventions": sum(1 for s in d.get("interventions", []) if s),
        "min_person_distance_xy_m": min(person_d) if person_d else math.nan,
        "policies": sorted(set(d.get("policy_sha256", []))),
        # feed packets dropped (unparsable, unsigned, forged, replayed, wrong source) and
        # estimates the plausibility gate refused, over the flight (cumulative columns)
        "feed_dropped": int(d["feed_dropped"][-1]) if n and "feed_dropped" in d else 0,
        "person_gated": int(d["person_gated"][-1]) if n and "person_gated" in d else 0,
        "teammates_gated": int(d["teammates_gated"][-1]) if n and "teammates_gated" in d else 0,
    }


def dumps_summary(table: pa.Table) -> str:
    return json.dumps(summary(table), default=float)
