"""Reference signals r(t) in um: square, ramp, sine, step, chirp and a CSV table.

Each reference is a small frozen dataclass with ``samples(t_s) -> ndarray`` evaluating r at an
array of times (s).  The master evaluates the whole run (plus the supervisor's horizon) once,
before the first step, so the per-step path only slices a precomputed array.

Conventions: amplitudes and offsets in um, frequencies in Hz, times in s.  Every signal is
defined for all t >= 0 (beyond the run's duration too: the supervisor looks ahead).
"""

from __future__ import annotations

import csv
import math
import re
import unicodedata
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.errors import UserError

__all__ = [
    "Chirp", "CsvTable", "MAX_REFERENCE_CSV_BYTES", "Ramp", "Reference", "Sine", "Square",
    "Step", "binary_dither_um", "read_reference_csv", "reference_frequency_hz",
]


@dataclass(frozen=True)
class Square:
    """Square wave between ``low_um`` and ``high_um``.

    Low on ``[0, first_rise_s)``, then high for half a period, low for half a period, and so on:
    r(t) = high for ``((t - first_rise_s) mod period_s) < period_s / 2`` and t >= first_rise_s.
    The study's square: 0 <-> 10 um, period 3 s, first rising edge at 1.5 s.
    """

    low_um: float = 0.0
    high_um: float = 10.0
    period_s: float = 3.0
    first_rise_s: float = 1.5

    kind = "square"

    def samples(self, t_s: np.ndarray) -> np.ndarray:
        t_s = np.asarray(t_s, dtype=float)
        # Half a sample of tolerance so an edge at k T falls on sample k despite rounding.
        phase_s = np.mod(t_s - self.first_rise_s + 1e-9, self.period_s)
        high = (t_s + 1e-9 >= self.first_rise_s) & (phase_s < self.period_s / 2.0)
        return np.where(high, self.high_um, self.low_um)

    def rising_edges_s(self, duration_s: float) -> np.ndarray:
        """Times of the rising edges in ``[0, duration_s)``, s."""
        count = max(0, math.ceil((duration_s - self.first_rise_s) / self.period_s))
        return self.first_rise_s + self.period_s * np.arange(count)


@dataclass(frozen=True)
class Step:
    """Step from ``initial_um`` to ``final_um`` at ``time_s``."""

    initial_um: float = 0.0
    final_um: float = 10.0
    time_s: float = 0.0

    kind = "step"

    def samples(self, t_s: np.ndarray) -> np.ndarray:
        t_s = np.asarray(t_s, dtype=float)
        return np.where(t_s + 1e-9 >= self.time_s, self.final_um, self.initial_um)


@dataclass(frozen=True)
class Ramp:
    """Ramp ``r = initial_um + slope_um_per_s (t - start_s)`` for t >= start_s, initial before.

    With ``final_um`` set the ramp holds that value once it reaches it (a ramp that stops).
    """

    slope_um_per_s: float = 20.0
    start_s: float = 0.0
    initial_um: float = 0.0
    final_um: float | None = None

    kind = "ramp"

    def samples(self, t_s: np.ndarray) -> np.ndarray:
        t_s = np.asarray(t_s, dtype=float)
        r = self.initial_um + self.slope_um_per_s * np.maximum(t_s - self.start_s, 0.0)
        if self.final_um is not None:
            r = np.minimum(r, self.final_um) if self.slope_um_per_s >= 0 else np.maximum(
                r, self.final_um
            )
        return r


@dataclass(frozen=True)
class Sine:
    """Sinusoid ``r = offset_um + amplitude_um sin(2 pi frequency_hz t + phase_deg)``."""

    amplitude_um: float = 10.0
    frequency_hz: float = 2.0
    offset_um: float = 0.0
    phase_deg: float = 0.0

    kind = "sine"

    def samples(self, t_s: np.ndarray) -> np.ndarray:
        t_s = np.asarray(t_s, dtype=float)
        angle = 2.0 * math.pi * self.frequency_hz * t_s + math.radians(self.phase_deg)
        return self.offset_um + self.amplitude_um * np.sin(angle)


@dataclass(frozen=True)
class Chirp:
    """Linear chirp ``offset + amplitude sin(2 pi (f0 t + (f1 - f0) t^2 / (2 sweep_s)))``.

    The instantaneous frequency goes linearly from ``f0_hz`` at t = 0 to ``f1_hz`` at
    ``sweep_s`` and stays at ``f1_hz`` afterwards (phase continuous).
    """

    amplitude_um: float = 5.0
    f0_hz: float = 0.5
    f1_hz: float = 8.0
    sweep_s: float = 5.0
    offset_um: float = 0.0

    kind = "chirp"

    def samples(self, t_s: np.ndarray) -> np.ndarray:
        t_s = np.asarray(t_s, dtype=float)
        rate = (self.f1_hz - self.f0_hz) / self.sweep_s
        t_in = np.minimum(t_s, self.sweep_s)
        cycles = self.f0_hz * t_in + 0.5 * rate * t_in**2 + self.f1_hz * (t_s - t_in)
        return self.offset_um + self.amplitude_um * np.sin(2.0 * math.pi * cycles)


@dataclass(frozen=True)
class CsvTable:
    """A reference read from a CSV file of ``t_s, r_um`` rows, linearly interpolated.

    The table holds after its last row.  :func:`read_reference_csv` validates the file.
    ``path`` is kept as written in the scenario (relative paths are resolved against the
    scenario's folder by the loader into ``resolved``).
    """

    path: str
    resolved: Path
    t_s: tuple[float, ...]
    r_um: tuple[float, ...]

    kind = "csv"

    def samples(self, t_s: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(t_s, dtype=float), self.t_s, self.r_um)


Reference = Square | Step | Ramp | Sine | Chirp | CsvTable


#: Largest reference table read, bytes (about a million rows of t_s, r_um).
MAX_REFERENCE_CSV_BYTES = 64 * 1024 * 1024


#: A unit at the end of a header name: ``t_ms``, ``r_nm``, ``time [ms]``, ``position (mm)``
_HEADER_UNIT = re.compile(r"(?:_|\s*[\[(]\s*)([a-zμ]+)\s*[\])]?\s*$")
#: Per column, the units that are not the table's (time in s, then the reference in µm): only
#: those are refused, so a name that merely ends in other letters is not
_OTHER_UNITS = ({"ms", "msec", "us", "usec", "μs", "ns", "min", "h", "hr"},
                {"nm", "mm", "cm", "m"})


def _check_header_units(header: list[str], path: Path, where: str) -> None:
    """Refuse a header row that names, for a column, a unit other than the table's (the time
    in s, the reference in µm): the values would be read as seconds and micrometres whatever
    it says.  Compared in NFKC lower case (the micro sign and the Greek mu alike)."""
    for column, (name, others, expected) in enumerate(zip(header, _OTHER_UNITS,
                                                          ("t_s", "r_um"))):
        match = _HEADER_UNIT.search(unicodedata.normalize("NFKC", name.strip()).lower())
        if match is not None and match.group(1) in others:
            raise UserError(f"{path}: row 1 names column {column + 1} {name.strip()!r}, in "
                            f"{match.group(1)}; expected {expected} (the table is read in "
                            f"seconds and micrometres: convert the column) ({where})")


#: Header names of a time column (with or without a unit: ``t_s``, ``time [s]``, ``Time``)
_TIME_NAMES = {"t", "time"}


def _check_header_order(header: list[str], path: Path, where: str) -> None:
    """Refuse a header row that names the time as its second column (``r_um, t_s``): the
    first column is read as the time whatever the header says, so the table ran swapped, and
    silently where both columns increase.  Called after :func:`_check_header_length`: the
    header holds two names."""
    name = unicodedata.normalize("NFKC", header[1].strip()).lower()
    if _HEADER_UNIT.sub("", name).strip() in _TIME_NAMES:
        raise UserError(f"{path}: row 1 names column 2 {header[1].strip()!r}, a time; expected "
                        f"the columns t_s, r_um in that order (the first column is read as the "
                        f"time: swap the columns) ({where})")


def _separator_hint(row: list[str]) -> str:
    """``"; ..."``, said in a refusal of ``row``, when it holds a tab or a ``;`` (a table
    separated by those is read as one value a row), else ``""``."""
    for char, name in (("\t", "a tab"), (";", "a ';'")):
        if any(char in cell for cell in row):
            return f"; the row holds {name}: the separator is a comma"
    return ""


def _check_header_length(header: list[str], path: Path, where: str) -> None:
    """Refuse a header row of other than two names (``x,t_s,extra`` over rows of two values):
    the rows are read as t_s, r_um whatever it names, so such a header ran silently."""
    if len(header) != 2:
        names = ", ".join(repr(name.strip()) for name in header)
        raise UserError(f"{path}: row 1 names {len(header)} "
                        f"{'column' if len(header) == 1 else 'columns'} ({names}), expected 2 "
                        f"(t_s, r_um{_separator_hint(header)}) ({where})")


def read_reference_csv(path: Path, where: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Read and validate a reference table: two numeric columns ``t_s, r_um``.

    An optional first header row (non-numeric) is skipped.  Refused, with a message naming the
    file and the row: fewer than two rows, a row (the header too) without exactly two values, an
    empty or non-numeric or non-finite value, times that do not increase strictly, and a first
    time other than 0.  The rows need not be evenly spaced: a table of breakpoints (``0,0`` ``1,5``
    ``2,5`` ``6,0``) is a piecewise-linear reference, as a recorded trajectory is.

    Returns
    -------
    (t_s, r_um) : tuple of tuples of float
    """
    from cosim.files import read_text_bounded

    try:
        text = read_text_bounded(path, MAX_REFERENCE_CSV_BYTES, "reference CSV")
    except UserError as exc:
        raise UserError(f"{where}: {exc}") from None
    try:
        rows = [row for row in csv.reader(text.splitlines(), strict=True)
                if row and any(c.strip() for c in row)]
    except csv.Error as exc:
        raise UserError(f"{path}: not a readable CSV table ({exc}; expected rows of t_s, r_um) "
                        f"({where})") from None
    times: list[float] = []
    values: list[float] = []
    numbers: list[int] = []  # each kept row's number, as the other messages count (header = 1)
    for number, row in enumerate(rows, start=1):
        if number == 1 and not _is_number(row[0]):
            _check_header_length(row, path, where)  # first: a tab or ';' table is one name
            _check_header_units(row, path, where)
            _check_header_order(row, path, where)
            continue
        if len(row) != 2:
            raise UserError(
                f"{path}: row {number} has {len(row)} values, expected 2 "
                f"(t_s, r_um{_separator_hint(row)}) ({where})"
            )
        for cell in row:
            if not _is_number(cell) or not math.isfinite(float(cell)):
                raise UserError(
                    f"{path}: row {number}: {cell.strip()!r} is not a finite number "
                    f"(gap or bad value; expected t_s, r_um{_separator_hint(row)}) ({where})"
                )
        times.append(float(row[0]))
        values.append(float(row[1]))
        numbers.append(number)
    if len(times) < 2:
        raise UserError(f"{path}: expected at least 2 rows of t_s, r_um ({where})")
    t = np.asarray(times)
    if t[0] != 0.0:
        raise UserError(f"{path}: the first time is {t[0]:g} s, expected 0 ({where})")
    dt = np.diff(t)
    if np.any(dt <= 0):
        row = numbers[int(np.argmax(dt <= 0)) + 1]
        raise UserError(f"{path}: times must increase strictly; row {row} does not ({where})")
    return tuple(times), tuple(values)


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def reference_frequency_hz(reference: Reference) -> float | None:
    """The frequency a pre-compensator is designed at: a sine's frequency, else None."""
    if isinstance(reference, Sine):
        return reference.frequency_hz
    return None


def reference_offset_um(reference: Reference) -> float:
    """The level a sine or a chirp oscillates about (``offset_um``), else 0: what the
    pre-compensator passes by, filtering only the oscillation (its DC gain is not 1)."""
    if isinstance(reference, (Sine, Chirp)):
        return float(reference.offset_um)
    return 0.0


def level_before_start_um(reference: Reference) -> float:
    """The reference as held before t = 0, where the pre-compensator starts at rest: a step's
    ``initial_um`` and a square's ``low_um`` (so that a step or a first rise at t = 0 is a step
    Cpre sees), else r(0) (a sine's phase, a ramp's or a table's first value: no step into
    the lead filter at the start)."""
    if isinstance(reference, Step):
        return float(reference.initial_um)
    if isinstance(reference, Square):
        return float(reference.low_um)
    return float(reference.samples(np.zeros(1))[0])


def binary_dither_um(samples: int, amplitude_um: float, seed: int) -> np.ndarray:
    """A random binary dither: +/- ``amplitude_um`` with a new level at every sample.

    Its spectrum is flat up to the Nyquist frequency, so under a single tone or a ramp it
    excites the directions of the plant model the reference leaves unseen (the
    high-frequency gain among them) at the least amplitude for its power.

    Parameters
    ----------
    samples : int
        Length of the sequence.
    amplitude_um : float
        Level, um (>= 0; 0 gives zeros).
    seed : int
        Seed of the sequence (numpy's PCG64): the same seed, the same dither.
    """
    signs = np.random.default_rng(seed).integers(0, 2, size=samples) * 2 - 1
    return float(amplitude_um) * signs.astype(float)
