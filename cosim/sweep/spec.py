"""The sweep file: its schema, parsing and validation (``load_sweep``)."""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path


from cosim import schema
from cosim.errors import UserError
from cosim.files import read_toml

__all__ = [
    "DISTRIBUTIONS", "MAX_CASES", "PLANT_KINDS", "PLANT_KIND_KEY", "RandomDraw", "SweepSpec",
    "TOP_KEYS", "flatten_keys", "load_sweep", "parse_sweep",
]


#: Most cases a sweep may have (bases x configurations x grid points x draws).
MAX_CASES = 100_000
#: Keys of the sweep file's top level.
TOP_KEYS = {"name", "description", "base", "plant", "seed", "count", "set", "grid", "random",
            "configurations"}
#: The plant implementations a sweep may ask for.
PLANT_KINDS = ("lti", "fmu")
#: The scenario key that selects the plant implementation.
PLANT_KIND_KEY = "plant.kind"
#: Distributions of ``[random]`` entries.
DISTRIBUTIONS = ("uniform", "normal", "integers", "choice", "relative_uniform", "relative_normal")


@dataclass(frozen=True)
class RandomDraw:
    """One ``[random]`` entry: ``key`` drawn from ``distribution`` with ``parameters``."""

    key: str
    distribution: str
    parameters: tuple

    @property
    def relative(self) -> bool:
        """True when the draw scales the base scenario's value by ``1 + draw``."""
        return self.distribution.startswith("relative_")


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file."""

    name: str
    source: Path
    bases: tuple[Path, ...]
    plant_kind: str
    seed: int | None
    count: int
    fixed: dict = field(default_factory=dict)
    grid: dict = field(default_factory=dict)
    random: tuple[RandomDraw, ...] = ()
    configurations: dict = field(default_factory=dict)
    description: str = ""

    @property
    def varied_keys(self) -> tuple[str, ...]:
        """Grid keys then random keys, in file order: the parameter columns of ``cases.csv``."""
        return tuple(self.grid) + tuple(d.key for d in self.random)


def _is_distribution(value: object) -> bool:
    return isinstance(value, dict) and bool(value) and set(value) <= set(DISTRIBUTIONS)


def flatten_keys(table: dict, prefix: str = "", *, leaf: Callable[[object], bool] = None) -> dict:
    """Flatten nested TOML tables into dotted keys (``a = {b = 1}`` -> ``{"a.b": 1}``).

    Quoted dotted keys (``"a.b" = 1``) and nested tables mean the same.  ``leaf(value)`` stops
    the descent at a table that is a value (a ``[random]`` distribution), as does a scenario
    key whose value is a table (:func:`_table_valued_keys`).
    """
    out = {}
    for key, value in table.items():
        dotted = f"{prefix}.{key}" if prefix else key
        if isinstance(value, dict) and value and not (leaf and leaf(value)) \
                and dotted not in _table_valued_keys():
            out.update(flatten_keys(value, dotted, leaf=leaf))
        else:
            out[dotted] = value
    return out


def _table_valued_keys() -> frozenset[str]:
    """The scenario keys whose value is itself a table (``plant.fmu_parameters``): a sweep sets
    and varies them whole, so :func:`flatten_keys` stops there."""
    from cosim.loop.scenario import SECTIONS

    return frozenset(f"{section}.{key.name}" for section, declared in SECTIONS.items()
                     for key in declared.keys if key.kind == "table")


def _table(doc: dict, key: str, where: str) -> dict:
    return schema.table(doc, key, where)


def _parse_bases(doc: dict, path: Path) -> tuple[Path, ...]:
    if "base" not in doc:
        raise UserError(f"{path}: missing key 'base' (the base scenario file, relative to {path.name})")
    raw = doc["base"]
    entries = [raw] if isinstance(raw, str) else raw
    if not isinstance(entries, list) or not entries or not all(isinstance(e, str) for e in entries):
        raise UserError(f"{path}: 'base' must be a scenario file path or a non-empty list of them")
    bases = []
    for entry in entries:
        try:
            base = (path.parent / entry).resolve()
        except ValueError:  # a NUL character: no file has that name
            raise UserError(f"{path}: 'base' = {entry!r}: not a file name this system can "
                            "open") from None
        if base.is_dir():
            raise UserError(f"{path}: 'base' = {entry!r}: is a folder; expected a scenario TOML "
                            "file (relative to the sweep file's folder)")
        if not base.is_file():
            raise UserError(f"{path}: 'base' = {entry!r}: no such scenario file ({base.name} "
                            f"relative to the sweep file's folder)")
        bases.append(base)
    stems = [b.stem for b in bases]
    for stem in stems:
        if stems.count(stem) > 1:
            same = [entry for entry, b in zip(entries, bases) if b.stem == stem]
            raise UserError(f"{path}: 'base' lists {len(same)} scenario files named {stem!r} "
                            f"({', '.join(same)}): a case is named after its base's file, so "
                            "give each base a file name of its own")
    return tuple(bases)


def _parse_grid(doc: dict, path: Path) -> dict:
    grid = flatten_keys(_table(doc, "grid", str(path)))
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise UserError(f"{path}: [grid] '{key}' must be a non-empty list of values, "
                            f"got {values!r}")
    return grid


_INT64_MIN, _INT64_MAX = -2**63, 2**63 - 1


def _parse_draw(key: str, entry: object, where: str) -> RandomDraw:
    if not _is_distribution(entry) or len(entry) != 1:
        raise UserError(f"{where}: '{key}' must be one distribution, e.g. {{uniform = [0.0, 1.0]}}; "
                        f"allowed: {', '.join(DISTRIBUTIONS)}")
    (distribution, parameters), = entry.items()
    if not isinstance(parameters, list):
        raise UserError(f"{where}: '{key}' {distribution} needs a list, got "
                        f"{schema.shown_number(parameters)}")
    if distribution == "choice":
        if not parameters:
            raise UserError(f"{where}: '{key}' choice needs a non-empty list of values")
        return RandomDraw(key, distribution, tuple(parameters))
    if len(parameters) != 2 or not all(schema.is_finite_number(p) for p in parameters):
        shown = ", ".join(schema.shown_number(p) for p in parameters)
        raise UserError(f"{where}: '{key}' {distribution} needs two finite numbers, "
                        f"got [{shown}]")
    low, high = parameters
    if distribution == "integers":
        if not all(isinstance(p, int) for p in parameters) or low > high:
            raise UserError(f"{where}: '{key}' integers needs [low, high] with integers low <= high, "
                            f"got {parameters!r}")
        if low < _INT64_MIN or high > _INT64_MAX:  # the generator draws 64-bit integers
            raise UserError(f"{where}: '{key}' integers needs [low, high] within "
                            f"{_INT64_MIN}..{_INT64_MAX}, got {parameters!r}")
    elif distribution in ("uniform", "relative_uniform") and low > high:
        raise UserError(f"{where}: '{key}' {distribution} needs [low, high] with low <= high, "
                        f"got {parameters!r}")
    elif distribution in ("uniform", "relative_uniform") and not math.isfinite(
            float(high) - float(low)):
        raise UserError(f"{where}: '{key}' {distribution} needs [low, high] whose span high - "
                        f"low is a finite number, got {parameters!r}")
    elif distribution in ("normal", "relative_normal") and high < 0:
        raise UserError(f"{where}: '{key}' {distribution} needs [mean, std] with std >= 0, "
                        f"got {parameters!r}")
    if distribution == "relative_uniform" and low <= -1:
        raise UserError(f"{where}: '{key}' relative_uniform low = {low!r} would make the value "
                        "change sign or vanish (expected low > -1)")
    return RandomDraw(key, distribution, (float(low), float(high)) if distribution != "integers"
                      else (int(low), int(high)))


def _parse_random(doc: dict, path: Path) -> tuple[RandomDraw, ...]:
    table = flatten_keys(_table(doc, "random", str(path)), leaf=_is_distribution)
    # a plain number there is the sweep's seed or count misplaced; a distribution of the
    # scenario's own top-level `seed` is a draw like any other
    misplaced = [key for key in ("seed", "count") if key in table
                 and not _is_distribution(table[key])]
    if misplaced:
        raise UserError(f"{path}: [random] holds {', '.join(repr(k) for k in misplaced)}, "
                        "which are top-level keys of the sweep file: TOML puts a key under the "
                        "table above it, so write seed and count before the first [table]")
    return tuple(_parse_draw(k, v, f"{path}: [random]") for k, v in table.items())


def _parse_configurations(doc: dict, path: Path) -> dict:
    table = _table(doc, "configurations", str(path))
    out = {}
    for name, overrides in table.items():
        if not isinstance(overrides, dict):
            raise UserError(f"{path}: [configurations] '{name}' must be a table of scenario "
                            f"overrides, got {overrides!r}")
        out[name] = flatten_keys(overrides)
    return out


def _check_key_shapes(path: Path, tables: dict[str, dict]) -> None:
    """Every varied or set key names a scenario key, ``key`` or ``section.key``: a deeper one
    (``plant.b1_scale.x``) was refused only later, or as an unknown key of its section."""
    for table, keys in tables.items():
        for key in keys:
            parts = key.split(".")
            if len(parts) > 2 or not all(parts):
                raise UserError(f"{path}: [{table}] '{key}': expected 'key' or 'section.key' "
                                "(a scenario key; a key whose value is a table takes the "
                                "table whole: 'plant.fmu_parameters' = {...})")


def _parse_int(doc: dict, key: str, path: Path, minimum: int) -> int | None:
    if key not in doc:
        return None
    return schema.integer(doc[key], str(path), key, low=minimum)


def _keys_set(key: str, values) -> set[str]:
    """The dotted keys a varied ``key`` sets over ``values``: a table given to a section or to
    a table of one is merged into it (``plant = {noise_std_um = 0.001}`` sets
    ``plant.noise_std_um`` only), any other value sets ``key`` itself."""
    keys = set()
    for value in values:
        table = isinstance(value, dict) and value and key not in _table_valued_keys()
        keys.update(flatten_keys(value, key) if table else (key,))
    return keys


def _set_by(varied: dict) -> dict:
    """``{dotted key set: [the varied keys that set it]}`` of ``{varied key: values}``."""
    out: dict = {}
    for key, values in varied.items():
        for dotted in _keys_set(key, values):
            out.setdefault(dotted, []).append(key)
    return out


def parse_sweep(doc: dict, path: Path) -> SweepSpec:
    """Validate a parsed sweep file; ``path`` locates the base scenarios and names errors.

    Raises
    ------
    UserError
        Unknown or missing keys, a base scenario that does not exist, an empty grid list, a
        malformed distribution, random draws without ``seed`` and ``count`` (or the reverse), a
        key varied twice, a key both set and varied.
    """
    path = Path(path)
    if "base" not in doc and isinstance(doc.get("reference"), dict):
        # a scenario where a sweep is expected: say so, as `cosim run` does of a sweep file,
        # instead of listing every table of the scenario as an unknown key
        raise UserError(f"{path}: a scenario file (it has [reference]), not a sweep (run it "
                        f"with: cosim run {path}; a sweep over it: cosim new sweep NAME --base "
                        f"{path})")
    schema.check_keys(doc, TOP_KEYS, str(path))
    name = schema.string(doc.get("name", path.stem), str(path), "name")
    if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,99}", name):
        raise UserError(f"{path}: name = {name!r}: expected letters, digits, '_', '.', '-' "
                        "(a folder name, not starting with '.' or '-', at most 100 characters)")
    description = schema.string(doc.get("description", ""), str(path), "description")
    plant_kind = schema.choice(doc.get("plant", "lti"), str(path), "plant", PLANT_KINDS)
    bases = _parse_bases(doc, path)
    fixed = flatten_keys(_table(doc, "set", str(path)))
    grid = _parse_grid(doc, path)
    draws = _parse_random(doc, path)
    configurations = _parse_configurations(doc, path)
    _check_key_shapes(path, {"set": fixed, "grid": grid, "random": [d.key for d in draws],
                             **{f"configurations.{name}": overrides
                                for name, overrides in configurations.items()}})
    seed = _parse_int(doc, "seed", path, 0)
    count = _parse_int(doc, "count", path, 1)
    if draws and (seed is None or count is None):
        misplaced = sorted({f"'{key}' in [{table}]" for table, values in doc.items()
                            if isinstance(values, dict)
                            for key in ("seed", "count") if key in values})
        hint = (f"; found {', '.join(misplaced)}: if meant for the sweep, write them before "
                "the first [table] (TOML puts a key under the table above it)"
                if misplaced else "")
        raise UserError(f"{path}: [random] needs 'seed' (an integer >= 0) and 'count' "
                        f"(the number of draws, >= 1){hint}")
    if not draws and count is not None:
        raise UserError(f"{path}: 'count' = {count} but there is no [random] table to draw from")
    n_cases = (len(bases) * max(1, len(configurations)) * math.prod(len(v) for v in grid.values())
               * (count or 1))
    if n_cases > MAX_CASES:
        raise UserError(f"{path}: the sweep has {n_cases} cases (bases x configurations x grid "
                        f"points x count); expected at most {MAX_CASES}")
    # a table of values is merged into its section: [grid] plant = [{noise_std_um = 1}] sets
    # plant.noise_std_um, as that key given itself would, so each is compared by the keys it sets
    drawn = {d.key: d.parameters if d.distribution == "choice" else (None,) for d in draws}
    set_in_grid, set_in_random = _set_by(grid), _set_by(drawn)
    for table, by_key in (("grid", set_in_grid), ("random", set_in_random)):
        twice = sorted(key for key, setters in by_key.items() if len(setters) > 1)
        if twice:
            raise UserError(f"{path}: [{table}] sets key(s) {twice} twice (a key and a table "
                            "that holds it); vary a key once")
    twice = sorted(set(set_in_grid) & set(set_in_random))
    if twice:
        raise UserError(f"{path}: key(s) {twice} are both in [grid] and [random]; vary a key once")
    replaced = set(set_in_grid) | set(_set_by(     # a relative draw scales the value [set] gives
        {d.key: drawn[d.key] for d in draws if not d.relative}))
    set_and_varied = sorted(set(fixed) & replaced)
    if set_and_varied:
        raise UserError(f"{path}: key(s) {set_and_varied} are both in [set] and varied ([grid] or "
                        "a [random] draw that is not relative), which would replace the set "
                        "value; set a key or vary it")
    configured_and_varied = sorted({key for overrides in configurations.values()
                                    for key in overrides} & replaced)
    if configured_and_varied:
        raise UserError(f"{path}: key(s) {configured_and_varied} are both in [configurations] "
                        "and varied ([grid] or a [random] draw that is not relative), which "
                        "would replace the configuration's value in every case; give each key "
                        "in one place")
    return SweepSpec(name=name, source=path, bases=bases, plant_kind=plant_kind, seed=seed,
                     count=count or 1, fixed=fixed, grid=grid, random=draws,
                     configurations=configurations, description=description)


def load_sweep(path: Path | str) -> SweepSpec:
    """Read and validate a sweep file (see the module docstring for its schema).

    ``path`` is resolved as ``cosim sweep`` resolves its argument
    (:func:`cosim.paths.resolve_shipped`): a path that exists wins; else the same relative path
    among the shipped data (``"scenarios/sweeps/monte_carlo.toml"``), else a shipped sweep by
    name (``"monte_carlo"``); when nothing matches, the error lists the shipped names.
    """
    from cosim.paths import SWEEPS_DIR, resolve_shipped_argument

    path = resolve_shipped_argument(path, SWEEPS_DIR, "sweep", "load_sweep")
    return parse_sweep(read_toml(path, "sweep file"), path)
