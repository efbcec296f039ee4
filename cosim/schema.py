"""One small declarative schema for the toolchain's TOML files.

Every file the toolchain reads (scenarios, sweeps, the plant and design files) is checked with
the functions here, so that one mistake gives one kind of message everywhere: the file, the key
(``section.key``) and what was expected.  A :class:`Section` declares its :class:`Key` objects
once; the same declaration validates a table (:meth:`Section.read`), lists the unknown keys of a
whole file at once (:func:`unknown_keys`), writes the Markdown reference
(:meth:`Section.markdown`) and the annotated template of ``cosim new scenario``
(:meth:`Section.template`).

The value checks (:func:`number`, :func:`integer`, :func:`choice`, :func:`boolean`,
:func:`string`, :func:`number_list`) can also be called alone, for the few keys whose rule is
not a bound (a list of coefficients, a derived default).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable

from cosim.errors import UserError

__all__ = [
    "Key", "REQUIRED", "Section", "boolean", "check_keys", "choice", "file_name", "integer",
    "is_finite_number", "missing", "shown_number",
    "number", "number_list", "plain_scalar", "qualified", "refuse_unknown_keys", "string", "table",
    "toml_value", "unknown_keys",
]


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


#: The default of a key that must be given.
REQUIRED: Any = _Required()


def qualified(section: str, key: str) -> str:
    """``section.key`` (``key`` alone at the top level)."""
    return f"{section}.{key}" if section else key


def _fmt(x: float) -> str:
    """A bound as a reader writes it: 0.001, 3600, 1e6."""
    return f"{x:g}".replace("e+0", "e").replace("e+", "e")


def _type_name(value: Any) -> str:
    return type(value).__name__


def plain_scalar(value: Any) -> Any:
    """A number of another type as the plain Python ``bool``, ``int`` or ``float`` it stands for
    (NumPy's ``bool_``, ``int64``, ``float32``, ...: a :class:`numbers.Integral` not a bool
    becomes an ``int``, any other :class:`numbers.Real` a ``float``); anything else unchanged,
    to be judged by the check that called this."""
    import numbers
    import sys

    if isinstance(value, (bool, str)) or type(value) in (int, float):
        return value
    numpy = sys.modules.get("numpy")  # a NumPy scalar exists only once NumPy is imported
    if numpy is not None and isinstance(value, numpy.bool_):
        return bool(value)
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return float(value)
    return value


# --------------------------------------------------------------------------------------------
# Value checks


def missing(where: str, name: str, expected: str) -> UserError:
    """The error of a required key that is absent."""
    return UserError(f"{where}: missing key '{name}' (expected {expected})")


def is_finite_number(value: object) -> bool:
    """A finite int or float, not a bool (an int beyond the largest float is not one)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an integer of more than 308 digits
        return False


def shown_number(value: object) -> str:
    """A value as a message shows it: its repr, but an integer that no float holds as what it
    is (its digits may be thousands, past what ``str`` of an int converts)."""
    if isinstance(value, int) and not isinstance(value, bool) and not is_finite_number(value):
        return "an integer beyond the largest float (about 1.8e308)"
    return repr(value)


def number(value: Any, where: str, name: str, *, low: float | None = None,
           high: float | None = None, low_open: bool = False) -> float:
    """A finite float (ints accepted) within ``[low, high]`` (``(low, high]`` with low_open)."""
    value = plain_scalar(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UserError(f"{where}: {name} = {value!r}: expected a number, got {_type_name(value)}")
    if not is_finite_number(value):
        raise UserError(f"{where}: {name} = {shown_number(value)}: expected a finite number")
    value = float(value)
    if low is not None and (value < low or (low_open and value <= low)):
        bound = f"> {low:g}" if low_open else f">= {low:g}"
        raise UserError(f"{where}: {name} = {value:g}: expected {bound}")
    if high is not None and value > high:
        raise UserError(f"{where}: {name} = {value:g}: expected <= {high:g}")
    return value


def integer(value: Any, where: str, name: str, *, low: int | None = None,
            high: int | None = None) -> int:
    """An integer (not a bool, not a float) within ``[low, high]``."""
    value = plain_scalar(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise UserError(f"{where}: {name} = {value!r}: expected an integer, got "
                        f"{_type_name(value)}")
    if (low is not None and value < low) or (high is not None and value > high):
        span = f"{low}..{high}" if high is not None else f">= {low}"
        raise UserError(f"{where}: {name} = {shown_number(value)}: expected an integer {span}")
    return value


def choice(value: Any, where: str, name: str, allowed: Iterable[str]) -> str:
    """One of the ``allowed`` strings."""
    allowed = tuple(allowed)
    if not isinstance(value, str) or value not in allowed:
        raise UserError(f"{where}: {name} = {value!r}: expected one of {', '.join(allowed)}")
    return value


def boolean(value: Any, where: str, name: str) -> bool:
    """``true`` or ``false`` (not 0/1)."""
    value = plain_scalar(value)
    if not isinstance(value, bool):
        raise UserError(f"{where}: {name} = {value!r}: expected true or false")
    return value


def string(value: Any, where: str, name: str) -> str:
    """A string."""
    if not isinstance(value, str):
        raise UserError(f"{where}: {name} = {value!r}: expected a string, got {_type_name(value)}")
    return value


def file_name(text: str | None, where: str, name: str) -> None:
    """Refuse an empty (or blank) file name: it resolves to the scenario's own folder, and the
    refusal then blamed that folder ("is a folder"), not the empty value."""
    if text is not None and not text.strip():
        raise UserError(f"{where}: {name} = {text!r}: expected a file name")


def value_table(value: Any, where: str, name: str, prefix: str = "") -> dict[str, int | float | bool]:
    """A table of names to scalars: finite numbers (integers kept as such) or booleans (the
    start values of an FMU's parameters, say).  A nested table is a dotted name, as TOML reads
    an unquoted one: ``{ spring.c = 1e4 }`` is ``{"spring.c": 1e4}``."""
    if not isinstance(value, dict):
        raise UserError(f"{where}: {name} = {value!r}: expected a table of names to numbers or "
                        f"booleans, got {_type_name(value)}")
    out = {}
    for key, item in value.items():
        dotted = f"{prefix}{key}"
        item = plain_scalar(item)
        if isinstance(item, dict):
            out.update(value_table(item, where, name, prefix=f"{dotted}."))
        elif isinstance(item, (bool, int)):
            out[dotted] = item
        else:
            out[dotted] = number(item, where, f"{name}.{dotted}")
    return out


def number_list(value: Any, where: str, name: str, *, length: int | None = None,
                low: float | None = None, low_open: bool = False,
                what: str = "numbers") -> list[float]:
    """A list of finite numbers (``length`` of them if given), each checked like :func:`number`."""
    if not isinstance(value, list):
        raise UserError(f"{where}: {name} = {value!r}: expected a list of {what}, got "
                        f"{_type_name(value)}")
    out = [number(v, where, f"{name}[{i}]", low=low, low_open=low_open)
           for i, v in enumerate(value)]
    if length is not None and len(out) != length:
        raise UserError(f"{where}: {name} has {len(out)} entries: expected {length} ({what})")
    return out


def table(doc: dict, key: str, where: str, *, required: bool = False) -> dict:
    """The sub-table ``doc[key]`` (``{}`` when absent and not required)."""
    if key not in doc:
        if required:
            raise UserError(f"{where}: missing table [{key}]")
        return {}
    value = doc[key]
    if not isinstance(value, dict):
        raise UserError(f"{where}: [{key}] must be a table, got {_type_name(value)}")
    return value


def check_keys(doc: dict, allowed: Iterable[str], where: str, section: str = "") -> None:
    """Refuse keys of ``doc`` outside ``allowed``, all of them in one message."""
    allowed = set(allowed)
    unknown = sorted(set(doc) - allowed)
    if unknown:
        label = f"[{section}] " if section else ""
        raise UserError(f"{where}: {label}unknown key(s) {unknown}; allowed: "
                        f"{', '.join(sorted(allowed))}")


# --------------------------------------------------------------------------------------------
# Declarations


@dataclass(frozen=True)
class Key:
    """One key of a table: its type, default, bounds and meaning.

    ``kind`` is ``"number"``, ``"integer"``, ``"choice"``, ``"boolean"``, ``"string"`` or
    ``"table"`` (names to numbers or booleans, :func:`value_table`).  A
    ``default`` of :data:`REQUIRED` makes the key required; ``None`` means "not set" (no
    saturation, the file's stem, ...), told in words by ``default_doc``.  ``example`` is what
    the template writes (the default when not given).
    """

    name: str
    kind: str
    doc: str
    default: Any = REQUIRED
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    choices: tuple[str, ...] = ()
    default_doc: str | None = None
    example: Any = None

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    def expected(self) -> str:
        """What a value must be, in words (``a number > 0, <= 3600``)."""
        if self.kind == "number":
            bounds = []
            if self.low is not None:
                bounds.append(f"> {_fmt(self.low)}" if self.low_open else f">= {_fmt(self.low)}")
            if self.high is not None:
                bounds.append(f"<= {_fmt(self.high)}")
            return "a number" + (" " + ", ".join(bounds) if bounds else "")
        if self.kind == "integer":
            if self.low is not None and self.high is not None:
                return f"an integer {self.low}..{self.high}"
            return "an integer" + (f" >= {self.low}" if self.low is not None else "")
        if self.kind == "choice":
            return "one of " + ", ".join(f'"{c}"' for c in self.choices)
        if self.kind == "boolean":
            return "true or false"
        if self.kind == "table":
            return "a table of names to numbers or booleans"
        return "a string"

    def check(self, value: Any, where: str, section: str = "") -> Any:
        """Validate a given value of this key."""
        name = qualified(section, self.name)
        if self.kind == "number":
            return number(value, where, name, low=self.low, high=self.high,
                          low_open=self.low_open)
        if self.kind == "integer":
            return integer(value, where, name, low=self.low, high=self.high)
        if self.kind == "choice":
            return choice(value, where, name, self.choices)
        if self.kind == "boolean":
            return boolean(value, where, name)
        if self.kind == "string":
            return string(value, where, name)
        if self.kind == "table":
            return value_table(value, where, name)
        raise ValueError(f"unknown key kind {self.kind!r}")

    def read(self, table: dict, where: str, section: str = "") -> Any:
        """The key's value in ``table`` (checked), or its default; refuse a missing required key."""
        if self.name not in table:
            if self.required:
                raise missing(where, qualified(section, self.name), self.expected())
            return self.default
        return self.check(table[self.name], where, section)

    def default_text(self) -> str:
        """The default for the reference: ``required``, a TOML value, or ``default_doc``."""
        if self.required:
            return "required"
        if self.default_doc is not None:
            return self.default_doc
        return toml_value(self.default)


@dataclass(frozen=True)
class Section:
    """A table of keys (``name`` is ``""`` for the top level of a file)."""

    name: str
    doc: str
    keys: tuple[Key, ...]

    def names(self) -> set[str]:
        return {k.name for k in self.keys}

    def key(self, name: str) -> Key:
        (found,) = [k for k in self.keys if k.name == name]
        return found

    def read(self, table: dict, where: str, section: str | None = None) -> dict[str, Any]:
        """Every key's checked value (defaults filled in), after refusing unknown keys.

        ``section`` names the table in messages when it is not :attr:`name` (``weights.f``).
        """
        section = self.name if section is None else section
        check_keys(table, self.names(), where, section)
        return {k.name: k.read(table, where, section) for k in self.keys}

    def markdown(self, heading: str | None = None) -> str:
        """The section's reference table in Markdown."""
        title = heading or (f"`[{self.name}]`" if self.name else "Top level")
        lines = [f"### {title}", "", self.doc, "",
                 "| key | value | default | meaning |", "|---|---|---|---|"]
        for k in self.keys:
            lines.append(f"| `{k.name}` | {k.expected()} | {k.default_text()} | {k.doc} |")
        return "\n".join(lines) + "\n"

    def template(self, values: dict[str, Any] | None = None, *, header: bool = True) -> str:
        """TOML text: the required keys and the given ``values`` set, every other key commented
        out at its default (or at an example value, marked as one, where the default is none or
        derived), each under a comment with its meaning."""
        values = values or {}
        lines = [f"[{self.name}]"] if self.name and header else []
        for k in self.keys:
            default = "required" if k.required else f"default {k.default_text()}"
            lines.append(f"# {k.doc} ({k.expected()}; {default})")
            if k.name in values:
                lines.append(f"{k.name} = {toml_value(values[k.name])}")
            elif k.required:
                example = k.example if k.example is not None else _placeholder(k)
                lines.append(f"{k.name} = {toml_value(example)}")
            elif k.default is None:
                example = k.example if k.example is not None else _placeholder(k)
                lines.append(f"# {k.name} = {toml_value(example)}  # an example, not the default")
            else:
                lines.append(f"# {k.name} = {toml_value(k.default)}")
        return "\n".join(lines) + "\n"


def _placeholder(key: Key) -> Any:
    if key.kind == "choice":
        return key.choices[0]
    if key.kind == "boolean":
        return False
    if key.kind == "string":
        return "..."
    if key.kind == "table":
        return {}
    if key.kind == "integer":
        return key.low if key.low is not None else 0
    return key.low if key.low is not None and not key.low_open else 1.0


#: The escapes of a TOML basic string; any other control character is written as \uXXXX.
_TOML_ESCAPES = {"\\": "\\\\", '"': '\\"', "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f",
                 "\r": "\\r"}


def toml_value(value: Any) -> str:
    """A scalar as TOML writes it (strings quoted, booleans lower case; a table of scalars as
    an inline table)."""
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {toml_value(v)}" for k, v in value.items()) \
            + " }" if value else "{}"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + "".join(_toml_character(c) for c in value) + '"'
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _toml_character(character: str) -> str:
    """One character of a TOML basic string: escaped when TOML wants it escaped."""
    if character in _TOML_ESCAPES:
        return _TOML_ESCAPES[character]
    return f"\\u{ord(character):04X}" if character < " " or character == "\x7f" else character


def _toml_key(key: str) -> str:
    """A key as TOML writes it: bare when it can be, else quoted (an FMU's ``a.b[1]``)."""
    import re

    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else toml_value(str(key))


def unknown_keys(doc: dict, sections: dict[str, Section]) -> list[str]:
    """Every unknown key of a document, as ``section.key``, in one list.

    ``sections`` maps a table name (``""`` for the top level) to its :class:`Section`; a table
    of ``doc`` that is not a dict is left to :meth:`Section.read` to refuse.
    """
    found = []
    top = sections[""]
    for key, value in doc.items():
        if key in sections and key != "":
            if isinstance(value, dict):
                found += [qualified(key, k) for k in sorted(set(value) - sections[key].names())]
        elif key not in top.names():
            found.append(key)
    return sorted(found)


def refuse_unknown_keys(doc: dict, sections: dict[str, Section], where: str) -> None:
    """One :class:`UserError` listing every unknown key of ``doc``, each with what is allowed."""
    unknown = unknown_keys(doc, sections)
    if not unknown:
        return
    by_section: dict[str, list[str]] = {}
    for dotted in unknown:
        section, _, key = dotted.rpartition(".")
        by_section.setdefault(section, []).append(key)
    parts = []
    for section, keys in by_section.items():
        label = f"[{section}] " if section else ""
        allowed = sections[section].names() | ({s for s in sections if s} if not section else set())
        parts.append(f"{label}unknown key(s) {keys} (allowed: {', '.join(sorted(allowed))})")
    raise UserError(f"{where}: " + "; ".join(parts))
