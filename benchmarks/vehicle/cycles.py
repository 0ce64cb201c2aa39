"""Drive cycles: the speed (and, where the regulation gives them, gear) the driver must follow.

Built in (``cycle(name)``; ``list_cycles()`` lists them):

* ``ece15``, ``eudc``, ``nedc``: generated from the UNECE R83/R101 segment table
  (``data/ece15_eudc_segments.csv``) with its gears; NEDC = 4 × ECE-15 + EUDC, 1180 s, 11.01 km.
* ``wltc3b`` (UN GTR No. 15 class 3b), ``udds`` (FTP-72), ``hwfet``, ``us06``: 1 Hz tables from
  NREL FASTSim (Apache-2.0, see ``data/NOTICE-fastsim``), which carry the public EPA/UNECE tables.
* ``ftp75``: UDDS followed by its first 505 s again (the hot-start phase 3; the 10-minute soak
  between the phases is left out, as in every drive-trace tool), 1874 s, 17.77 km.

Any user file ``time_s,speed_kmh[,gear]`` loads with :func:`load_csv`; a malformed file raises
:class:`CycleFileError` naming the file, the line and the fix.

Between samples the speed is linear in time (the regulations define the cycles that way), so the
distance is the trapezoidal integral and :meth:`DriveCycle.resample` interpolates linearly.  The
gear of a sample holds until the next sample; gear 0 means the clutch is disengaged (neutral,
gear change, or the "K" phases of ECE-15/EUDC).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

__all__ = [
    "DriveCycle",
    "CycleFileError",
    "cycle",
    "list_cycles",
    "load_csv",
    "tolerance_band",
    "KMH",
]

KMH = 1.0 / 3.6  #: one km/h in m/s


class CycleFileError(ValueError):
    """A drive-cycle file or table that cannot be read (the message names the file, line and fix)."""


@dataclass(frozen=True, eq=False)
class DriveCycle:
    """One drive cycle sampled at increasing times.

    Attributes:
        name: short name (``"nedc"``, a file stem, ...).
        time_s: sample times [s], strictly increasing, starting at 0.
        speed_mps: target vehicle speed [m/s] at the samples (≥ 0), linear in between.
        gear: prescribed gear per sample (int, 0 = clutch disengaged), held until the next
            sample; ``None`` when the cycle leaves the gear to the vehicle's shift strategy.
    """

    name: str
    time_s: np.ndarray
    speed_mps: np.ndarray
    gear: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.time_s, dtype=float)
        v = np.asarray(self.speed_mps, dtype=float)
        if t.ndim != 1 or v.shape != t.shape or t.size < 2:
            raise CycleFileError(
                f"cycle {self.name!r}: time_s and speed_mps must be 1-D arrays of one length ≥ 2, "
                f"got shapes {t.shape} and {v.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
            raise CycleFileError(f"cycle {self.name!r}: time_s must be finite and strictly increasing")
        if not (np.all(np.isfinite(v)) and np.all(v >= 0)):
            raise CycleFileError(f"cycle {self.name!r}: speeds must be finite and ≥ 0 m/s")
        object.__setattr__(self, "time_s", t)
        object.__setattr__(self, "speed_mps", v)
        if self.gear is not None:
            g = np.asarray(self.gear)
            if g.shape != t.shape or not np.issubdtype(g.dtype, np.integer) or np.any(g < 0):
                raise CycleFileError(f"cycle {self.name!r}: gear must be integers ≥ 0, one per sample "
                                     "(0 = clutch disengaged), or None for the shift map")
            object.__setattr__(self, "gear", g.astype(np.int64))

    @property
    def duration_s(self) -> float:
        """Length of the cycle [s]."""
        return float(self.time_s[-1] - self.time_s[0])

    @property
    def distance_km(self) -> float:
        """Distance driven at the target speed [km] (trapezoidal rule = exact for linear speed)."""
        v, t = self.speed_mps, self.time_s
        return float(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(t))) / 1000.0

    @property
    def max_speed_kmh(self) -> float:
        return float(np.max(self.speed_mps)) * 3.6

    def speed_at(self, t_s: np.ndarray) -> np.ndarray:
        """Target speed [m/s] at any times [s] (linear interpolation, 0 after the end)."""
        return np.interp(t_s, self.time_s, self.speed_mps, right=0.0)

    def gear_at(self, t_s: np.ndarray) -> np.ndarray | None:
        """Prescribed gear at any times (the gear of the last sample at or before t), or None."""
        if self.gear is None:
            return None
        idx = np.clip(np.searchsorted(self.time_s, t_s, side="right") - 1, 0, len(self.time_s) - 1)
        return self.gear[idx]

    def resample(self, rate_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(t [s], speed [m/s], gear or None) on a uniform grid at rate_hz covering the cycle."""
        rate_hz = float(rate_hz)
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a positive number of samples per second, got {rate_hz!r}")
        n = int(round(self.duration_s * rate_hz)) + 1
        t = self.time_s[0] + np.arange(n) / rate_hz
        return t, self.speed_at(t), self.gear_at(t)

    def acceleration(self, t_s: np.ndarray) -> np.ndarray:
        """Target acceleration [m/s²] at times t: the slope of the segment containing t."""
        slope = np.diff(self.speed_mps) / np.diff(self.time_s)
        idx = np.clip(np.searchsorted(self.time_s, t_s, side="right") - 1, 0, len(slope) - 1)
        return np.where(t_s >= self.time_s[-1], 0.0, slope[idx])

    def digest_bytes(self) -> bytes:
        """The data that defines the cycle, as bytes (for cache keys)."""
        parts = [self.time_s.astype("<f8").tobytes(), self.speed_mps.astype("<f8").tobytes()]
        if self.gear is not None:
            parts.append(self.gear.astype("<i8").tobytes())
        return b"|".join(parts)


#: The highest speed a cycle file may ask for [km/h]: the electronic limit of road cars (250 km/h);
#: the fastest regulatory cycles (WLTC class 3 extra-high, US06) peak near 130 km/h.
MAX_SPEED_KMH = 250.0
#: The highest gear [–]: production car gearboxes have at most 10 forward gears.
MAX_GEAR = 10


def _err(path: str, line: int | None, what: str, fix: str) -> CycleFileError:
    where = f"{path}, line {line}" if line is not None else path
    return CycleFileError(f"{where}: {what}. {fix}")


def _parse_rows(path: str, lines: list[str]) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """Header fields and (line number, fields) of the data rows; '#' lines and blanks skipped."""
    header: list[str] | None = None
    rows: list[tuple[int, list[str]]] = []
    for lineno, fields in enumerate(csv.reader(lines), start=1):
        if not fields or not "".join(fields).strip() or fields[0].lstrip().startswith("#"):
            continue
        fields = [f.strip() for f in fields]
        if header is None:
            header = [f.lower() for f in fields]
        else:
            rows.append((lineno, fields))
    if header is None:
        raise _err(path, None, "the file is empty", "Write a header 'time_s,speed_kmh[,gear]' and at least two rows")
    return header, rows


def load_csv(path: str | Path, name: str | None = None) -> DriveCycle:
    """Read a cycle file with header ``time_s,speed_kmh`` and an optional ``gear`` column.

    Times [s] must be strictly increasing (they are shifted to start at 0); speeds [km/h] finite
    and ≥ 0; gears non-negative integers (0 = clutch disengaged).  Lines starting with '#' are
    comments.  Errors name the file and line.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise CycleFileError(
            f"{path}: no such drive-cycle file. Give the path of a CSV 'time_s,speed_kmh[,gear]' "
            f"or one of the built-in names {list_cycles()}"
        ) from None
    except IsADirectoryError:
        raise CycleFileError(f"{path}: is a directory, not a drive-cycle file. Give a CSV 'time_s,speed_kmh[,gear]'"
                             ) from None
    except OSError as exc:
        raise CycleFileError(f"{path}: cannot read the drive-cycle file ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8-sig")  # a byte-order mark (spreadsheet exports) is accepted
    except UnicodeDecodeError as exc:
        raise CycleFileError(f"{path}: not UTF-8 text (byte 0x{raw[exc.start]:02X} at offset {exc.start}). "
                             "Save the cycle as a UTF-8 CSV 'time_s,speed_kmh[,gear]'") from None
    return _cycle_from_text(str(path), text.splitlines(), name or path.stem)


def _cycle_from_text(path: str, lines: list[str], name: str) -> DriveCycle:
    header, rows = _parse_rows(path, lines)
    for col in ("time_s", "speed_kmh"):
        if col not in header:
            raise _err(path, None, f"missing column {col!r} (header is {','.join(header)!r})",
                       "The header must be 'time_s,speed_kmh' with an optional ',gear'")
    i_t, i_v = header.index("time_s"), header.index("speed_kmh")
    i_g = header.index("gear") if "gear" in header else None
    if len(rows) < 2:
        raise _err(path, None, f"{len(rows)} data row(s)", "A cycle needs at least two samples")
    t = np.empty(len(rows))
    v = np.empty(len(rows))
    g = np.zeros(len(rows), dtype=np.int64) if i_g is not None else None
    for k, (lineno, fields) in enumerate(rows):
        if len(fields) != len(header):
            raise _err(path, lineno, f"{len(fields)} fields where the header has {len(header)}",
                       "Give one value per column on every line")
        try:
            t[k] = float(fields[i_t])
            v[k] = float(fields[i_v])
        except ValueError:
            raise _err(path, lineno, f"not a number in {fields!r}",
                       "time_s and speed_kmh must be decimal numbers") from None
        if not math.isfinite(t[k]):
            raise _err(path, lineno, f"time_s is {fields[i_t]!r}", "Times must be finite numbers")
        if not math.isfinite(v[k]) or v[k] < 0:
            raise _err(path, lineno, f"speed_kmh is {fields[i_v]!r}",
                       "Speeds must be finite and ≥ 0 km/h (a cycle never reverses)")
        if v[k] > MAX_SPEED_KMH:
            raise _err(path, lineno, f"speed_kmh is {fields[i_v]!r}",
                       f"Speeds above {MAX_SPEED_KMH:g} km/h are not a road drive cycle (is the column in m/s·10 "
                       "or mph·10?)")
        if k > 0 and t[k] <= t[k - 1]:
            raise _err(path, lineno, f"time_s {t[k]:g} does not increase (previous {t[k - 1]:g})",
                       "Sort the rows by time and remove duplicated times")
        if g is not None:
            try:
                gk = float(fields[i_g])
            except ValueError:
                gk = float("nan")
            if not (math.isfinite(gk) and gk == int(gk) and 0 <= gk <= MAX_GEAR):
                raise _err(path, lineno, f"gear is {fields[i_g]!r}",
                           f"Gears must be integers 0…{MAX_GEAR} (0 = clutch disengaged), or drop the gear column")
            g[k] = int(gk)
    return DriveCycle(name, t - t[0], v * KMH, g)


# --- ECE-15 / EUDC from the segment table ---------------------------------------------------

def _segment_gear(code: str) -> int:
    """Gear of a segment-table entry: '3' or '4 (5->4 ...)' or '5 (or 6)' → that gear;
    'PM' (neutral), 'K1' (clutch disengaged in 1st), '-' (gear change) → 0 (clutch open)."""
    head = code.strip().split(" ")[0]
    return int(head) if head.isdigit() else 0


def _segments(part: str) -> DriveCycle:
    path = "data/ece15_eudc_segments.csv"
    lines = resources.files("benchmarks").joinpath(path).read_text(encoding="utf-8").splitlines()
    rows = [r for r in csv.reader(lines) if r and not r[0].startswith("#") and r[0] == part]
    if not rows:
        raise CycleFileError(f"{path}: no segments for {part!r}; the table must list ECE and EUDC rows")
    t_end = int(float(rows[-1][3]))
    t = np.arange(t_end + 1, dtype=float)
    v = np.zeros_like(t)
    gear = np.zeros(t.shape, dtype=np.int64)
    for r in rows:
        t0, t1, v0, v1 = float(r[2]), float(r[3]), float(r[4]), float(r[5])
        sel = (t >= t0) & (t <= t1)
        v[sel] = v0 + (v1 - v0) * (t[sel] - t0) / (t1 - t0)
        gear[(t >= t0) & (t < t1)] = _segment_gear(r[7])
    return DriveCycle(part.lower(), t, v * KMH, gear)


def _concat(name: str, parts: list[DriveCycle]) -> DriveCycle:
    """Join cycles end to start (each must end where the next begins, at standstill)."""
    ts, vs, gs = [parts[0].time_s], [parts[0].speed_mps], [parts[0].gear]
    offset = parts[0].time_s[-1]
    for c in parts[1:]:
        ts.append(c.time_s[1:] + offset)
        vs.append(c.speed_mps[1:])
        gs.append(None if c.gear is None else c.gear[1:])
        offset += c.time_s[-1]
    gear = None if any(g is None for g in gs) else np.concatenate(gs)
    return DriveCycle(name, np.concatenate(ts), np.concatenate(vs), gear)


def _table(stem: str, name: str) -> DriveCycle:
    ref = resources.files("benchmarks").joinpath(f"data/{stem}.csv")
    return _cycle_from_text(f"benchmarks/data/{stem}.csv", ref.read_text(encoding="utf-8").splitlines(), name)


def _ftp75() -> DriveCycle:
    udds = _table("udds", "udds")
    keep = udds.time_s <= 505.0
    phase3 = DriveCycle("udds505", udds.time_s[keep], udds.speed_mps[keep])
    return _concat("ftp75", [udds, phase3])


_BUILDERS = {
    "ece15": lambda: _segments("ECE"),
    "eudc": lambda: _segments("EUDC"),
    "nedc": lambda: _concat("nedc", [_segments("ECE")] * 4 + [_segments("EUDC")]),
    "wltc3b": lambda: _table("wltc_3b", "wltc3b"),
    "udds": lambda: _table("udds", "udds"),
    "ftp75": _ftp75,
    "hwfet": lambda: _table("hwfet", "hwfet"),
    "us06": lambda: _table("us06", "us06"),
}


def list_cycles() -> list[str]:
    """Names of the built-in cycles."""
    return list(_BUILDERS)


def cycle(name_or_path: str | Path) -> DriveCycle:
    """A built-in cycle by name (see :func:`list_cycles`) or a user CSV by path."""
    key = str(name_or_path).lower().replace("-", "").replace("_", "")
    aliases = {"wltc": "wltc3b", "wltp": "wltc3b", "ece": "ece15", "ftp72": "udds", "hwy": "hwfet"}
    key = aliases.get(key, key)
    if key in _BUILDERS:
        c = _BUILDERS[key]()
        return DriveCycle(key, c.time_s, c.speed_mps, c.gear)
    p = Path(name_or_path)
    if p.suffix.lower() == ".csv" or p.exists():
        return load_csv(p)
    raise CycleFileError(
        f"unknown drive cycle {str(name_or_path)!r}: expected one of {list_cycles()} or the path of a CSV "
        "file with columns time_s,speed_kmh[,gear]"
    )


def tolerance_band(c: DriveCycle, t_s: np.ndarray, dv_kmh: float = 2.0, dt_s: float = 1.0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper speed limits [m/s] at times t of the regulatory tolerance band.

    The band (UN R83 / GTR 15, 40 CFR 86.115) is ±dv_kmh on speed combined with ±dt_s on time:
    the trace is inside at t when it lies within [min v_ref − dv, max v_ref + dv] over
    [t − dt_s, t + dt_s].  The extremes of a piecewise-linear trace over a window lie at the
    window ends or at samples inside it, so both are evaluated exactly.
    """
    t_s = np.asarray(t_s, dtype=float)
    lo_t, hi_t = t_s - dt_s, t_s + dt_s
    v_lo = np.minimum(c.speed_at(lo_t), c.speed_at(hi_t))
    v_hi = np.maximum(c.speed_at(lo_t), c.speed_at(hi_t))
    i0 = np.searchsorted(c.time_s, lo_t, side="left")
    i1 = np.searchsorted(c.time_s, hi_t, side="right")
    # samples strictly inside each window: sliding min/max over the sample array
    width = int(np.max(i1 - i0)) if len(t_s) else 0
    n = len(c.time_s)
    for j in range(width):
        idx = i0 + j
        inside = idx < i1
        vals = c.speed_mps[np.clip(idx, 0, n - 1)]
        v_lo = np.where(inside, np.minimum(v_lo, vals), v_lo)
        v_hi = np.where(inside, np.maximum(v_hi, vals), v_hi)
    return v_lo - dv_kmh * KMH, v_hi + dv_kmh * KMH
