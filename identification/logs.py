"""Identification logs: the CSV ``time_s,u_pct,theta_deg`` that rigs and the Pi loop write.

Format (stable; the Pi runtime writes it and users bring it from their own rigs):

* UTF-8 text, comma separated, one header line naming the columns; lines starting with ``#``
  (before or after the header) are comments and are kept as metadata.
* Required columns, in any order: ``time_s`` (seconds, strictly increasing), ``u_pct`` (PWM duty
  in percent, −100…100, sign = direction) and ``theta_deg`` (measured plate angle in degrees).
  Extra columns are allowed and ignored by the estimators (they are read as floats when they
  parse, otherwise dropped).
* Degrees only at this edge: :class:`Log` holds the angle in radians (``theta_rad``).
* **Gaps**: a ``nan`` (or empty) ``u_pct`` or ``theta_deg`` marks a sample without a usable
  reading — the Pi loop writes such rows after an ADC fault.  They are kept in the :class:`Log`
  (``Log.gaps``), and :meth:`Log.segments` splits the log at them (and at pauses in ``time_s``)
  into the uniformly sampled pieces the estimators run on.  ``time_s`` must always be finite.

Errors are :class:`LogError` (a ``ValueError``) naming the file, the line and the column.

    log = read_log("rig.csv")                 # -> Log(time_s, u_pct, theta_rad, extra, comments)
    for seg in log.segments(min_samples=50):  # the gap-free, uniformly sampled pieces
        ...
    write_log("sim.csv", time_s=t, u_pct=u, theta_rad=theta)
    with LogWriter("run.csv") as w:           # streaming, for a loop (buffered, flushed in blocks)
        w.write(t, u, theta_rad)
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field
from typing import IO

import numpy as np

__all__ = ["Log", "LogError", "LogWriter", "read_log", "write_log", "REQUIRED_COLUMNS", "describe_samples"]

#: The columns every log must have (any order; extra columns are ignored).
REQUIRED_COLUMNS = ("time_s", "u_pct", "theta_deg")
_U_LIMIT = 100.0 + 1e-9


class LogError(ValueError):
    """A log file or log arrays that cannot be used (the message says where and how to fix)."""


@dataclass(frozen=True)
class Log:
    """One identification record, SI inside.

    Attributes:
        time_s: sample times [s], strictly increasing, shape (n,).
        u_pct: applied duty [%] in [−100, 100], held from each sample to the next (ZOH); NaN
            marks a gap.
        theta_rad: measured plate angle [rad]; NaN marks a gap.
        extra: further numeric columns by name (ignored by the estimators).
        comments: the ``#`` lines of the file, without the ``#``.
    """

    time_s: np.ndarray
    u_pct: np.ndarray
    theta_rad: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    comments: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        arrays = {}
        for name in ("time_s", "u_pct", "theta_rad"):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.ndim != 1:
                raise LogError(f"{name} must be a 1-D array, got shape {a.shape}")
            arrays[name] = a
        n = arrays["time_s"].size
        for name, a in arrays.items():
            if a.size != n:
                raise LogError(f"{name} has {a.size} samples but time_s has {n}; all columns need one value per sample")
            # NaN marks a gap in u or θ (kept, see Log.segments); infinities and a NaN time are errors.
            bad = np.flatnonzero(np.isinf(a) if name != "time_s" else ~np.isfinite(a))
            if bad.size:
                raise LogError(f"{name} is not finite at sample {int(bad[0])} (value {a[bad[0]]!r})"
                               + ("; mark a missing reading with nan" if name != "time_s" else ""))
        if n < 3:
            raise LogError(f"a log needs at least 3 samples, got {n}")
        dt = np.diff(arrays["time_s"])
        bad = np.flatnonzero(dt <= 0)
        if bad.size:
            i = int(bad[0])
            raise LogError(
                f"time_s must increase strictly: sample {i + 1} ({arrays['time_s'][i + 1]!r} s) is not after "
                f"sample {i} ({arrays['time_s'][i]!r} s)"
            )
        bad = np.flatnonzero(np.abs(np.nan_to_num(arrays["u_pct"])) > _U_LIMIT)
        if bad.size:
            i = int(bad[0])
            raise LogError(
                f"u_pct must be a duty in [-100, 100] %, sample {i} has {arrays['u_pct'][i]!r}; "
                "if the log stores a fraction, multiply by 100"
            )
        for name, a in arrays.items():
            object.__setattr__(self, name, a)
        object.__setattr__(self, "extra", {k: np.asarray(v, dtype=float) for k, v in self.extra.items()})
        object.__setattr__(self, "comments", tuple(self.comments))

    # ------------------------------------------------------------------ views
    def __len__(self) -> int:
        return int(self.time_s.size)

    @property
    def theta_deg(self) -> np.ndarray:
        """The angle in degrees (as in the file)."""
        return np.degrees(self.theta_rad)

    @property
    def dt(self) -> float:
        """The median sample period [s]."""
        return float(np.median(np.diff(self.time_s)))

    @property
    def duration(self) -> float:
        """Time from the first to the last sample [s]."""
        return float(self.time_s[-1] - self.time_s[0])

    @property
    def gaps(self) -> np.ndarray:
        """True for the samples without a usable reading (NaN u or θ)."""
        return ~(np.isfinite(self.u_pct) & np.isfinite(self.theta_rad))

    def with_gaps(self, mask: np.ndarray) -> Log:
        """The same log with the samples where ``mask`` is True marked as gaps (θ and u set to NaN)."""
        m = np.asarray(mask, dtype=bool)
        if m.shape != self.time_s.shape:
            raise LogError(f"the gap mask has shape {m.shape}, the log has {len(self)} samples")
        return Log(self.time_s, np.where(m, np.nan, self.u_pct), np.where(m, np.nan, self.theta_rad),
                   self.extra, self.comments)

    def segments(self, min_samples: int = 3, rtol: float = 0.05) -> list[Log]:
        """The gap-free, uniformly sampled pieces of the log, each with ≥ ``min_samples`` samples.

        The log is cut at every gap sample (NaN u or θ) and wherever the sample period differs from
        the median by more than ``rtol`` (a pause or dropped rows).  Each piece keeps the original
        sample numbers in ``extra["sample"]`` so that a result can name samples of the file.
        """
        n = len(self)
        ok = ~self.gaps
        d = np.diff(self.time_s)
        if ok.sum() >= 2:
            both = ok[1:] & ok[:-1]
            med = float(np.median(d[both])) if both.any() else float(np.median(d))
        else:
            med = float(np.median(d))
        brk = np.zeros(n, dtype=bool)  # a new piece starts at sample i
        brk[1:] = np.abs(d - med) > rtol * med
        out = []
        start = None
        for i in range(n + 1):
            end_here = i == n or not ok[i] or (brk[i] and start is not None)
            if end_here and start is not None:
                if i - start >= max(int(min_samples), 3):
                    sl = slice(start, i)
                    extra = {k: v[sl] for k, v in self.extra.items()}
                    if "sample" not in self.extra:
                        extra["sample"] = np.arange(start, i, dtype=float)
                    out.append(Log(self.time_s[sl], self.u_pct[sl], self.theta_rad[sl], extra, self.comments))
                start = None
            if i < n and ok[i] and start is None:
                start = i
        return out

    def require_segments(self, min_samples: int, what: str) -> list[Log]:
        """:meth:`segments` with at least one piece, or a :class:`LogError` that says why not."""
        segs = self.segments(min_samples)
        if not segs:
            ng = int(self.gaps.sum())
            longest = max((len(s) for s in self.segments(3)), default=0)
            raise LogError(
                f"{what} needs a gap-free, uniformly sampled stretch of at least {min_samples} samples; this log "
                f"has {ng} gap sample(s) of {len(self)} and its longest clean stretch is {longest} samples")
        return segs

    def is_uniform(self, rtol: float = 0.05) -> bool:
        """True when every sample period is within ``rtol`` of the median."""
        d = np.diff(self.time_s)
        return bool(np.all(np.abs(d - self.dt) <= rtol * self.dt))

    def require_uniform(self, rtol: float = 0.05) -> float:
        """The sample period [s]; raises :class:`LogError` if the log is not uniformly sampled."""
        if not self.is_uniform(rtol):
            d = np.diff(self.time_s)
            i = int(np.argmax(np.abs(d - self.dt)))
            raise LogError(
                f"this method needs uniform sampling; the median period is {self.dt * 1e3:.3f} ms but "
                f"samples {i}→{i + 1} are {d[i] * 1e3:.3f} ms apart (a dropped sample or a pause?). "
                "Resample the log or cut it at the gap (Log.slice)"
            )
        return self.dt

    def slice(self, start_s: float | None = None, stop_s: float | None = None) -> Log:
        """The samples with start_s ≤ time_s < stop_s (either bound may be None)."""
        m = np.ones(len(self), dtype=bool)
        if start_s is not None:
            m &= self.time_s >= start_s
        if stop_s is not None:
            m &= self.time_s < stop_s
        return Log(self.time_s[m], self.u_pct[m], self.theta_rad[m],
                   {k: v[m] for k, v in self.extra.items()}, self.comments)

    def write(self, path: str | os.PathLike[str]) -> None:
        """Write this log as CSV (see :func:`write_log`)."""
        write_log(path, time_s=self.time_s, u_pct=self.u_pct, theta_rad=self.theta_rad,
                  extra=self.extra, comments=self.comments)


def _parse_float(text: str, *, path: str, line: int, column: str) -> float:
    if column != "time_s" and text.strip() == "":
        return math.nan  # an empty reading is a gap
    try:
        v = float(text)
    except ValueError:
        raise LogError(f"{path}, line {line}, column {column!r}: {text.strip()!r} is not a number") from None
    if math.isnan(v) and column != "time_s":
        return v  # a gap (the Pi loop writes nan after an ADC fault); see Log.segments
    if not math.isfinite(v):
        raise LogError(f"{path}, line {line}, column {column!r}: {text.strip()!r} is not a finite number"
                       + ("" if column == "time_s" else "; mark a missing reading with nan"))
    return v


def read_log(path: str | os.PathLike[str]) -> Log:
    """Read a ``time_s,u_pct,theta_deg`` CSV (extra columns ignored) into a :class:`Log`."""
    spath = os.fspath(path)
    try:
        fh = open(spath, encoding="utf-8-sig", newline="")  # a byte-order mark is accepted
    except OSError as exc:
        raise LogError(f"cannot open log {spath!r}: {exc.strerror}") from None
    comments: list[str] = []
    header: list[str] | None = None
    rows: list[list[float]] = []
    lines: list[int] = []
    extra_cols: dict[str, list[float]] = {}
    with fh:
        try:
            reader = csv.reader(fh)
            for cells in reader:
                line = reader.line_num
                if not cells or all(not c.strip() for c in cells):
                    continue
                if cells[0].lstrip().startswith("#"):
                    comments.append(",".join(cells).lstrip()[1:].strip())
                    continue
                if header is None:
                    header = [c.strip() for c in cells]
                    missing = [c for c in REQUIRED_COLUMNS if c not in header]
                    if missing:
                        raise LogError(
                            f"{spath}, line {line}: the header {header} lacks column(s) {missing}; a log needs "
                            f"the columns {list(REQUIRED_COLUMNS)} (time in s, duty in %, angle in degrees)"
                        )
                    dupes = sorted({c for c in header if header.count(c) > 1})
                    if dupes:
                        raise LogError(f"{spath}, line {line}: column(s) {dupes} appear more than once")
                    idx = [header.index(c) for c in REQUIRED_COLUMNS]
                    extra_idx = {c: i for i, c in enumerate(header) if c not in REQUIRED_COLUMNS and c}
                    extra_cols = {c: [] for c in extra_idx}
                    continue
                if len(cells) != len(header):
                    raise LogError(
                        f"{spath}, line {line}: {len(cells)} fields but the header has {len(header)} "
                        f"({','.join(header)})"
                    )
                lines.append(line)
                rows.append([_parse_float(cells[i], path=spath, line=line, column=c)
                             for i, c in zip(idx, REQUIRED_COLUMNS)])
                for c, i in list(extra_idx.items()):
                    try:
                        extra_cols[c].append(float(cells[i]))
                    except ValueError:  # a non-numeric extra column is dropped, not an error
                        del extra_idx[c]
                        extra_cols.pop(c)
        except UnicodeDecodeError:
            raise LogError(f"{spath} is not UTF-8 text (is it a binary file?)") from None
        except csv.Error as exc:
            raise LogError(f"{spath}: not a readable CSV file ({exc})") from None
    if header is None:
        raise LogError(f"{spath} has no header line; the first line must be {','.join(REQUIRED_COLUMNS)}")
    if len(rows) < 3:
        raise LogError(f"{spath} has {len(rows)} data line(s); a log needs at least 3 samples")
    if not any(math.isfinite(r[1]) and math.isfinite(r[2]) for r in rows):
        raise LogError(f"{spath}: every one of its {len(rows)} data lines is a gap (nan u_pct or theta_deg)")
    data = np.asarray(rows, dtype=float)
    bad = np.flatnonzero(np.diff(data[:, 0]) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise LogError(
            f"{spath}, line {lines[i]}, column 'time_s': {data[i, 0]!r} s is not after the previous sample's "
            f"{data[i - 1, 0]!r} s; time must increase strictly (sort the log or remove duplicated rows)"
        )
    bad = np.flatnonzero(np.abs(np.nan_to_num(data[:, 1])) > _U_LIMIT)
    if bad.size:
        i = int(bad[0])
        raise LogError(
            f"{spath}, line {lines[i]}, column 'u_pct': {data[i, 1]!r} is outside the duty range [-100, 100] %; "
            "if the log stores a fraction of full duty, multiply by 100"
        )
    return Log(data[:, 0], data[:, 1], np.radians(data[:, 2]),
               {c: np.asarray(v) for c, v in extra_cols.items()}, tuple(comments))


def describe_samples(index: np.ndarray, time_s: np.ndarray | None = None, limit: int = 6) -> str:
    """'samples 10–19 (t = 0.020–0.038 s), 500' — runs of sample numbers, for messages."""
    idx = np.unique(np.asarray(index, dtype=int))
    if idx.size == 0:
        return "no samples"
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    parts = []
    for r in runs[:limit]:
        a, b = int(r[0]), int(r[-1])
        txt = f"{a}" if a == b else f"{a}–{b}"
        if time_s is not None:
            txt += f" (t = {time_s[a]:.3f} s)" if a == b else f" (t = {time_s[a]:.3f}–{time_s[b]:.3f} s)"
        parts.append(txt)
    more = f" and {len(runs) - limit} more run(s)" if len(runs) > limit else ""
    return f"{idx.size} sample(s): " + ", ".join(parts) + more


def write_log(
    path: str | os.PathLike[str],
    *,
    time_s: np.ndarray,
    u_pct: np.ndarray,
    theta_rad: np.ndarray | None = None,
    theta_deg: np.ndarray | None = None,
    extra: dict[str, np.ndarray] | None = None,
    comments: tuple[str, ...] | list[str] = (),
) -> None:
    """Write a log CSV; give the angle as exactly one of ``theta_rad`` or ``theta_deg``.

    The arrays are validated as a :class:`Log` first, so a file written here always reads back.
    """
    if (theta_rad is None) == (theta_deg is None):
        raise LogError("give the angle as exactly one of theta_rad= or theta_deg=")
    th = np.asarray(theta_rad, dtype=float) if theta_rad is not None else np.radians(np.asarray(theta_deg, dtype=float))
    log = Log(time_s, u_pct, th, dict(extra or {}), tuple(comments))
    names = list(REQUIRED_COLUMNS) + list(log.extra)
    cols = [log.time_s, log.u_pct, log.theta_deg] + [log.extra[k] for k in log.extra]
    for k, v in log.extra.items():
        if v.shape != log.time_s.shape:
            raise LogError(f"extra column {k!r} has {v.size} values, the log has {len(log)} samples")
    with open(os.fspath(path), "w", encoding="utf-8", newline="") as fh:
        for c in log.comments:
            fh.write(f"# {c}\n")
        fh.write(",".join(names) + "\n")
        table = np.column_stack(cols)
        np.savetxt(fh, table, delimiter=",", fmt="%.9g")


class LogWriter:
    """Streaming writer of the same CSV, for a running loop.

    Rows are buffered in memory and written in blocks of ``flush_every`` rows, so a caller on a
    fast loop pays a list append per sample; call :meth:`flush` (or close) off the loop path.

    Args:
        path: output file (overwritten).
        extra_columns: names of further numeric columns passed to :meth:`write` after the angle.
        comments: ``#`` lines written before the header (e.g. the preset, the controller).
        flush_every: rows per block write.
    """

    def __init__(self, path: str | os.PathLike[str], extra_columns: tuple[str, ...] = (),
                 comments: tuple[str, ...] = (), flush_every: int = 5000):
        bad = [c for c in extra_columns if c in REQUIRED_COLUMNS or not c or "," in c]
        if bad:
            raise LogError(f"extra column names {bad} clash with the required ones or contain commas")
        self._fh: IO[str] | None = open(os.fspath(path), "w", encoding="utf-8", newline="")
        for c in comments:
            self._fh.write(f"# {c}\n")
        self._fh.write(",".join(list(REQUIRED_COLUMNS) + list(extra_columns)) + "\n")
        self._n_extra = len(extra_columns)
        self._rows: list[tuple[float, ...]] = []
        self._flush_every = max(int(flush_every), 1)
        self._last_t = -math.inf

    def write(self, time_s: float, u_pct: float, theta_rad: float, *extra: float) -> None:
        """Append one sample (angle in rad; written in degrees)."""
        if len(extra) != self._n_extra:
            raise LogError(f"expected {self._n_extra} extra value(s), got {len(extra)}")
        if not time_s > self._last_t:
            raise LogError(f"time_s must increase strictly: {time_s!r} s after {self._last_t!r} s")
        self._last_t = time_s
        self._rows.append((time_s, u_pct, math.degrees(theta_rad), *extra))
        if len(self._rows) >= self._flush_every:
            self.flush()

    def flush(self) -> None:
        """Write the buffered rows to the file."""
        if self._fh is None:
            raise LogError("the log writer is closed")
        if self._rows:
            self._fh.write("".join(",".join(f"{v:.9g}" for v in r) + "\n" for r in self._rows))
            self._rows.clear()
        self._fh.flush()

    def close(self) -> None:
        """Flush and close (idempotent)."""
        if self._fh is not None:
            self.flush()
            self._fh.close()
            self._fh = None

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
