"""Plant models of the PZT stage: the ten identified second-order models and the nominal G0.

A plant is ``G(s) = (b1 s + b0) / (s^2 + a1 s + a0)`` with input v in V and output y in um.
The same model written as poles, zero and gain is ``G(s) = k (s - z) / ((s - p1)(s - p2))``
with ``k = b1``, ``z = -b0 / b1`` and p1 <= p2 the (real, negative) roots of the denominator.

The data lives in ``models/plants.toml``; :func:`load_plant_set` reads and validates it.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim import schema
from cosim.errors import UserError
from cosim.files import MAX_TOML_BYTES, read_bytes_bounded, read_toml
from cosim.paths import PLANTS_FILE

__all__ = [
    "DEFAULT_NOMINAL_NAME", "PlantModel", "PlantSet", "default_identified_name",
    "load_plant_set", "model_pzk", "plant_from_entry",
]


@dataclass(frozen=True)
class PlantModel:
    """A second-order plant ``(b1 s + b0) / (s^2 + a1 s + a0)`` (v in V -> y in um)."""

    name: str
    b1: float
    b0: float
    a1: float
    a0: float

    @property
    def num(self) -> list[float]:
        """Numerator coefficients, highest power of s first."""
        return [self.b1, self.b0]

    @property
    def den(self) -> list[float]:
        """Monic denominator coefficients, highest power of s first."""
        return [1.0, self.a1, self.a0]

    @property
    def dc_gain_um_per_v(self) -> float:
        """Static gain G(0) = b0 / a0 in um/V."""
        return self.b0 / self.a0

    def tf(self):
        """The model as a ``control.TransferFunction``."""
        import control

        return control.tf(self.num, self.den)

    def poles(self) -> tuple[float, float]:
        """``(p1, p2)`` with p1 <= p2; raises ``ValueError`` for complex (or NaN) poles."""
        disc = self.a1 * self.a1 - 4.0 * self.a0
        if not disc >= 0:
            raise ValueError(f"{self.name}: complex poles (a1^2 - 4 a0 = {disc:g} < 0)")
        root = math.sqrt(disc)
        return (-self.a1 - root) / 2.0, (-self.a1 + root) / 2.0

    def poles_zero_gain(self) -> tuple[float, float, float, float]:
        """``(p1, p2, z, k)`` with p1 <= p2; raises ``ValueError`` for complex poles."""
        p1, p2 = self.poles()
        return p1, p2, -self.b0 / self.b1, self.b1

    @classmethod
    def from_poles_zero_gain(cls, p1: float, p2: float, z: float, k: float, name: str = "G_est"):
        """Build ``k (s - z) / ((s - p1)(s - p2))`` as a :class:`PlantModel`."""
        return cls(name=name, b1=float(k), b0=float(-k * z), a1=float(-(p1 + p2)), a0=float(p1 * p2))

    def is_stable(self) -> bool:
        """True when both poles are in the open left half plane."""
        return self.a1 > 0 and self.a0 > 0


@dataclass(frozen=True)
class PlantSet:
    """The identified plants G1..G10 and the published nominal G0, as read from a plant file."""

    identified: tuple[PlantModel, ...]
    nominal: PlantModel
    source: Path
    source_sha256: str | None = None
    """SHA-256 (hex) of the plant file's bytes, as read (None for a set built in code)."""

    def by_index(self, index_1based: int) -> PlantModel:
        """Identified plant by its 1-based index (G1 is index 1)."""
        if not 1 <= index_1based <= len(self.identified):
            raise UserError(
                f"plant index {index_1based} is out of range: expected 1..{len(self.identified)}"
            )
        return self.identified[index_1based - 1]


def _coefficients(entry: dict, key: str, where: str, expected_len: int) -> list[float]:
    what = "numerator [b1, b0]" if key == "num" else "denominator [1, a1, a0]"
    if key not in entry:
        raise schema.missing(where, key, f"a list of {expected_len} numbers, the {what}")
    return schema.number_list(entry[key], where, key, length=expected_len,
                              what=f"coefficients: the {what} of a strictly proper second-order "
                                   "model")


def plant_from_entry(entry: object, where: str, default_name: str | None = None) -> PlantModel:
    """Validate one plant table (``name``, ``num``, ``den``) and return the model.

    ``where`` names the file and entry in error messages; a table without ``name`` is called
    ``default_name`` (``where`` when that is None).  Refused: missing or non-numeric
    coefficients, an improper model (numerator degree above one), a non-monic or non-second-order
    denominator, a zero gain, a non-positive b1 or b0 (a negative gain or a zero outside the left
    half plane), and an unstable model.
    """
    if not isinstance(entry, dict):
        raise UserError(f"{where}: expected a table with keys name, num, den")
    name = schema.string(entry.get("name", where if default_name is None else default_name),
                         where, "name")
    if not name.strip():
        raise UserError(f"{where}: name = {name!r}: expected a non-empty name (it labels the "
                        "plant's rows and columns in the design's tables)")
    schema.check_keys(entry, ("name", "num", "den"), f"{where} ({name})")
    if "num" in entry and isinstance(entry["num"], list) and len(entry["num"]) > 2:
        raise UserError(
            f"{where} ({name}): improper model: numerator has {len(entry['num'])} coefficients; "
            "a plant must be strictly proper with numerator [b1, b0]"
        )
    b1, b0 = _coefficients(entry, "num", f"{where} ({name})", 2)
    lead, a1, a0 = _coefficients(entry, "den", f"{where} ({name})", 3)
    if lead != 1.0:
        raise UserError(f"{where} ({name}): 'den[0]' = {lead:g}; the denominator must be monic (1)")
    if b1 == 0.0 and b0 == 0.0:
        raise UserError(f"{where} ({name}): zero numerator (the plant has no gain)")
    if not (b1 > 0.0 and b0 > 0.0):
        raise UserError(
            f"{where} ({name}): num = [{b1:g}, {b0:g}]: expected b1 > 0 and b0 > 0 (a positive "
            "gain and a zero in the left half plane: the controllers are adapted through "
            "C G0 / G, which needs a minimum-phase plant)")
    model = PlantModel(name=name, b1=b1, b0=b0, a1=a1, a0=a0)
    if not model.is_stable():
        poles = np.roots([1.0, a1, a0])
        raise UserError(
            f"{where} ({name}): unstable model, poles {np.array2string(poles, precision=4)} "
            "(expected a1 > 0 and a0 > 0)"
        )
    return model


#: The name of a ``[nominal]`` table without ``name``; the k-th ``[[identified]]`` table without
#: one is ``G<k>`` (1-based), as the shipped file names them.
DEFAULT_NOMINAL_NAME = "G0"


def default_identified_name(index_1based: int) -> str:
    """``G<k>``: the name of the k-th ``[[identified]]`` table when it has none."""
    return f"G{index_1based}"


def _check_unique_names(path: Path, nominal: PlantModel, identified) -> None:
    """Refuse two plants of one file with the same name (they label the design's tables)."""
    entries = [("[nominal]", nominal.name)] + [
        (f"[[identified]] #{i + 1}", g.name) for i, g in enumerate(identified)]
    seen = {}
    for where, name in entries:
        if name in seen:
            raise UserError(
                f"{path}: {seen[name]} and {where} are both named {name!r} (a name left out is "
                f"{DEFAULT_NOMINAL_NAME} for [nominal] and G<k> for the k-th [[identified]]); "
                "expected a different name for each plant")
        seen[name] = where


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(read_bytes_bounded(path, MAX_TOML_BYTES, "plant file")).hexdigest()


def load_plant_set(path: Path | str | None = None) -> PlantSet:
    """Read and validate a plant file (default ``models/plants.toml``).

    Its top level holds ``[nominal]`` and ``[[identified]]`` only (any other key is refused). A
    ``[nominal]`` without ``name`` is ``G0``, the k-th ``[[identified]]`` without one ``G<k>``;
    two plants with one name are refused (naming both entries).
    """
    path = Path(path) if path is not None else PLANTS_FILE
    doc = read_toml(path, "plant file")
    # a misspelt table ([[identifed]]) dropped its plants from the set without a word
    schema.check_keys(doc, ("nominal", "identified"), str(path))
    if "nominal" not in doc:
        raise UserError(f"{path}: missing table [nominal]")
    if "identified" not in doc or (isinstance(doc["identified"], list) and not doc["identified"]):
        raise UserError(f"{path}: missing [[identified]] plant tables (expected at least one)")
    if isinstance(doc["identified"], dict):  # [identified], one bracket: one table, not a list
        raise UserError(f"{path}: [identified] is a single table; expected [[identified]] "
                        "tables (double brackets), one a plant")
    if not isinstance(doc["identified"], list):
        raise UserError(f"{path}: identified = {doc['identified']!r}: expected [[identified]] "
                        "tables (double brackets), one a plant with keys name, num, den")
    nominal = plant_from_entry(doc["nominal"], f"{path}: [nominal]", DEFAULT_NOMINAL_NAME)
    identified = tuple(
        plant_from_entry(entry, f"{path}: [[identified]] #{i + 1}", default_identified_name(i + 1))
        for i, entry in enumerate(doc["identified"])
    )
    _check_unique_names(path, nominal, identified)
    return PlantSet(identified=identified, nominal=nominal, source=path,
                    source_sha256=_file_sha256(path))


def model_pzk(model: PlantModel) -> tuple[float, float, float, float]:
    """``(p1, p2, z, k)`` of a model: NaN poles when they are complex, NaN zero when b1 = 0.

    Also used on raw estimates, which may be anything a faulty estimator returns.
    """
    z = -model.b0 / model.b1 if model.b1 != 0.0 else math.nan
    try:
        p1, p2 = model.poles()
    except (ValueError, OverflowError):
        return math.nan, math.nan, z, model.b1
    return p1, p2, z, model.b1
