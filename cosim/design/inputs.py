"""Inputs of the robust design: the validating loader of ``models/design.toml``.

The file holds the loop sample time, the three loop-shaping weights
``W(s) = gain (s + zero) / (s (s + pole))`` (zero and pole written as multiples of pi, in rad/s),
the PI gains the study publishes (``C(s) = kp + ki / s``) and the phase pre-compensator's fixed
pole and design frequencies.  :func:`load_design_inputs` refuses anything else with a
:class:`~cosim.errors.UserError` naming the file, the key and what was expected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from cosim import schema
from cosim.errors import UserError
from cosim.files import read_toml
from cosim.paths import MODELS_DIR

__all__ = [
    "CHARACTERS", "CHARACTER_NAMES", "DESIGN_FILE", "DesignInputs", "LoopShapingWeight",
    "PIGains", "load_design_inputs",
]

DESIGN_FILE = MODELS_DIR / "design.toml"

#: The controller characters, in the order fast, medium, smooth.
CHARACTERS: tuple[str, ...] = ("f", "m", "s")
CHARACTER_NAMES: dict[str, str] = {"f": "fast", "m": "medium", "s": "smooth"}


@dataclass(frozen=True)
class LoopShapingWeight:
    """A weight ``W(s) = gain (s + zero_rad_s) / (s (s + pole_rad_s))`` (PI-like with roll-off)."""

    gain: float
    zero_rad_s: float
    pole_rad_s: float

    @property
    def num(self) -> list[float]:
        """Numerator coefficients, highest power of s first."""
        return [self.gain, self.gain * self.zero_rad_s]

    @property
    def den(self) -> list[float]:
        """Denominator coefficients ``s^2 + pole s + 0`` (integrator at s = 0)."""
        return [1.0, self.pole_rad_s, 0.0]

    def tf(self):
        """The weight as a ``control.TransferFunction``."""
        import control

        return control.tf(self.num, self.den)


@dataclass(frozen=True)
class PIGains:
    """A PI controller ``C(s) = kp + ki / s`` (kp in V/um, ki in V/(um s))."""

    kp: float
    ki: float

    def tf(self):
        """The PI as a ``control.TransferFunction`` ``(kp s + ki) / s``."""
        import control

        return control.tf([self.kp, self.ki], [1.0, 0.0])


@dataclass(frozen=True)
class DesignInputs:
    """Everything ``models/design.toml`` defines, validated."""

    sample_time_s: float
    weights: dict[str, LoopShapingWeight]
    published_pi: dict[str, PIGains]
    precompensator_pole_rad_s: float
    design_frequencies_hz: tuple[float, ...]
    source: Path

    def published_bank(self) -> tuple[list[float], list[float]]:
        """The published bank as ``(kp, ki)`` lists in :data:`CHARACTERS` order (f, m, s)."""
        return ([self.published_pi[c].kp for c in CHARACTERS],
                [self.published_pi[c].ki for c in CHARACTERS])


_POSITIVE = dict(low=0.0, low_open=True)
_WEIGHT = schema.Section("weights", "A loop-shaping weight W(s) = gain (s + zero) / (s (s + pole)).", (
    schema.Key("gain", "number", "gain of the weight", **_POSITIVE),
    schema.Key("zero_over_pi", "number", "zero, in multiples of pi rad/s", **_POSITIVE),
    schema.Key("pole_over_pi", "number", "pole, in multiples of pi rad/s", **_POSITIVE),
))
_PI = schema.Section("published_pi", "A published PI C(s) = kp + ki / s.", (
    schema.Key("kp", "number", "proportional gain, V/um", **_POSITIVE),
    schema.Key("ki", "number", "integral gain, V/(um s)", **_POSITIVE),
))
_PRECOMPENSATOR = schema.Section("precompensator", "The pre-compensator's fixed pole and design "
                                 "frequencies.", (
    schema.Key("pole_rad_s", "number", "the pole a, rad/s", **_POSITIVE),
))
_TOP_KEYS = {"sample_time_s", "weights", "published_pi", "precompensator"}
_SAMPLE_TIME = schema.Key("sample_time_s", "number", "loop sample time, s", **_POSITIVE)


def _per_character(doc: dict, key: str, path: Path) -> dict[str, dict]:
    """The sub-tables ``[key.f]``, ``[key.m]``, ``[key.s]``, each required."""
    outer = schema.table(doc, key, str(path), required=True)
    schema.check_keys(outer, CHARACTERS, str(path), key)
    return {c: schema.table(outer, c, f"{path}: [{key}]", required=True) for c in CHARACTERS}


def _weight(table: dict, where: str, section: str) -> LoopShapingWeight:
    values = _WEIGHT.read(table, where, section)
    gain, zero_over_pi, pole_over_pi = (values[k] for k in ("gain", "zero_over_pi", "pole_over_pi"))
    if zero_over_pi == pole_over_pi:
        raise UserError(
            f"{where}: {section}.zero_over_pi equals {section}.pole_over_pi ({zero_over_pi:g}); "
            "the weight's zero "
            "would cancel its own pole (expected distinct values)"
        )
    return LoopShapingWeight(gain, zero_over_pi * math.pi, pole_over_pi * math.pi)


def _pi(table: dict, where: str, section: str) -> PIGains:
    values = _PI.read(table, where, section)
    return PIGains(values["kp"], values["ki"])


def _frequencies(table: dict, where: str) -> tuple[float, ...]:
    key = "precompensator.design_frequencies_hz"
    if "design_frequencies_hz" not in table:
        raise schema.missing(where, key, "a list of frequencies in Hz")
    values = table["design_frequencies_hz"]
    if not isinstance(values, list) or not values:
        raise UserError(f"{where}: '{key}' must be a non-empty list of numbers (Hz)")
    out = schema.number_list(values, where, key, low=0.0, low_open=True, what="frequencies, Hz")
    if len(set(out)) != len(out):
        raise UserError(f"{where}: '{key}' lists a frequency twice")
    return tuple(out)


def load_design_inputs(path: Path | str | None = None) -> DesignInputs:
    """Read and validate a design file (default ``models/design.toml``).

    Parameters
    ----------
    path : path-like, optional
        The TOML file; default the shipped ``models/design.toml``.

    Returns
    -------
    DesignInputs
        Sample time (s), weights (zero and pole in rad/s), published PI gains, the
        pre-compensator pole (rad/s) and design frequencies (Hz).

    Raises
    ------
    UserError
        Unreadable file, invalid TOML, a missing or unknown key, a non-numeric, non-finite or
        non-positive value (a zero weight gain makes the shaped plant unstabilisable).
    """
    path = Path(path) if path is not None else DESIGN_FILE
    doc = read_toml(path, "design file")
    schema.check_keys(doc, _TOP_KEYS, str(path))
    sample_time_s = _SAMPLE_TIME.read(doc, str(path))
    weights = {
        c: _weight(t, str(path), f"weights.{c}")
        for c, t in _per_character(doc, "weights", path).items()
    }
    published = {
        c: _pi(t, str(path), f"published_pi.{c}")
        for c, t in _per_character(doc, "published_pi", path).items()
    }
    pre = schema.table(doc, "precompensator", str(path), required=True)
    schema.check_keys(pre, {"pole_rad_s", "design_frequencies_hz"}, str(path), "precompensator")
    pole_rad_s = _PRECOMPENSATOR.key("pole_rad_s").read(pre, str(path), "precompensator")
    frequencies_hz = _frequencies(pre, str(path))
    nyquist_hz = 0.5 / sample_time_s
    above = [f for f in frequencies_hz if not f < nyquist_hz]
    if above:
        raise UserError(f"{path}: 'precompensator.design_frequencies_hz' = {above[0]:g} Hz is not "
                        f"below the Nyquist frequency {nyquist_hz:g} Hz of sample_time_s = "
                        f"{sample_time_s:g} s (expected every frequency below it)")
    return DesignInputs(
        sample_time_s=sample_time_s,
        weights=weights,
        published_pi=published,
        precompensator_pole_rad_s=pole_rad_s,
        design_frequencies_hz=frequencies_hz,
        source=path,
    )
