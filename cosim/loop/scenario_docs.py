"""The scenario schema as a reader sees it: the Markdown reference and the annotated template.

Both are written from the declarations in :mod:`cosim.loop.scenario` (its :data:`SECTIONS` and
:data:`REFERENCE`), so they cannot drift from what the loader accepts; ``docs/scenarios.md``
is :func:`reference_markdown` (a test keeps it so).  Regenerate it with::

    python -m cosim.loop.scenario_docs > docs/scenarios.md
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

from cosim.errors import UserError
from cosim.files import MANIFEST_NAME, make_output_folder, removed_if_left_empty, write_new_file
from cosim.loop import scenario as sc

__all__ = [
    "reference_markdown", "template", "write_template",
]

_INTRO = """\
# Scenario files: the reference

A scenario file (TOML) says what `cosim run` runs: the reference, the duration and sample time,
the plant, the control configuration (one fixed PI, or the switching supervisor), model
estimation in the loop and the phase pre-compensator.  Units are in the key names (`_s`, `_um`,
`_hz`, `_volt`, `_rad_s`).  Every table is optional except `[reference]`; every key is optional
except those marked *required*.  A key is required when no single value is natural for it:
the study runs sines at 2 and 5 Hz and ramps at 20 and 50 um/s, so a sine's frequency and a
ramp's slope must be written; the square wave defaults to the study's 0 <-> 10 um, 3 s.

`cosim new scenario NAME` writes an annotated template with every key below; the shipped
scenarios are in `scenarios/` of the repository, and an install runs them by name (`cosim run
square_cs`; `cosim new scenario NAME --from SHIPPED` copies one to edit).  An
unknown key, a missing required key or a value out of range
is refused with one message naming the file, the key and what is allowed (every unknown key of
the file at once).  Relative paths (`reference.path`, `plant.plants_file`, `plant.fmu_path`,
`control.design_file`, `estimation.onnx_path`) are relative to the scenario file.

This page is generated from the schema code (`python -m cosim.loop.scenario_docs`); a test
keeps it in sync.
"""


def reference_markdown() -> str:
    """The whole reference page (``docs/scenarios.md``)."""
    parts = [_INTRO, "## Top level\n", sc.TOP.markdown("Top-level keys"),
             "## `[reference]`\n", "`kind` selects the signal and the keys that apply.\n"]
    for kind, section in sc.REFERENCE.items():
        parts.append(section.markdown(f'`kind = "{kind}"`'))
    parts.append("## The other tables\n")
    for name, section in sc.SECTIONS.items():
        if name:
            parts.append(section.markdown())
    parts.append("## Rules across keys\n")
    parts.append("Beyond each key's range above, the loader checks:\n")
    parts.append("".join(f"- {rule}\n" for rule in sc.CROSS_KEY_RULES))
    return "\n".join(parts)


def template(name: str, kind: str = "square") -> str:
    """An annotated scenario file: required keys set, every other key commented at its default.

    Parameters
    ----------
    name : str
        The scenario's name (a folder name).
    kind : str
        The reference kind (one of :data:`cosim.loop.scenario.REFERENCE`).
    """
    if kind not in sc.REFERENCE:
        raise UserError(f"--reference {kind!r}: expected one of {', '.join(sc.REFERENCE)}")
    lines = [f"# {name}: a cosim scenario (every key: docs/scenarios.md, or from an install",
             "# `python -m cosim.loop.scenario_docs`).",
             "# Lines starting with '# key =' show the default (or an example, marked, where the",
             "# default is none or derived from another key); uncomment one to change it.", ""]
    # name stays commented: the results folder is then the file's stem, so a copied and renamed
    # template does not write over the original's results
    lines.append(sc.TOP.template({"duration_s": 6.0}))
    lines.append(sc.REFERENCE[kind].template({"kind": kind}))
    for section_name, section in sc.SECTIONS.items():
        if section_name:
            lines.append(section.template())
    return "\n".join(lines)


def _new_file_path(name: str, out_dir: Path, what: str = "scenario") -> tuple[str, Path]:
    """``(name, out_dir/<name>.toml)`` for a new ``what`` (scenario or sweep) file, refused when
    the name is not a folder name, is reserved, or the file exists."""
    name = name.removesuffix(".toml")
    if not sc._NAME_PATTERN.fullmatch(name):
        raise UserError(f"{what} name {name!r}: expected letters, digits, '_', '-' or '.' "
                        "(a folder name, not starting with '.' or '-', at most 100 characters)")
    if name == MANIFEST_NAME:
        raise UserError(f"{what} name {name!r}: reserved for the list of what cosim writes "
                        "into a folder (expected another name)")
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out {out_dir}: is not a folder")
    path = out_dir / f"{name}.toml"
    if path.exists() or path.is_symlink():
        raise UserError(f"{path}: exists; not overwritten (choose another name or --out)")
    return name, path


def _write_new_scenario(path: Path, text: str, out_dir: Path) -> None:
    with removed_if_left_empty(out_dir):
        make_output_folder(out_dir)
        write_new_file(path, text.encode("utf-8"),
                       exists="exists; not overwritten (choose another name or --out)")


def write_template(name: str, kind: str, out_dir: Path) -> Path:
    """Write ``out_dir/<name>.toml`` (refusing to overwrite) and check that it loads.

    ``name`` may be given as the file's name (``mine.toml``: the scenario ``mine``); ``out_dir``
    is made when missing (and removed again if the template is refused).
    """
    name, path = _new_file_path(name, out_dir)
    text = template(name, kind)
    if kind != "csv":  # a csv template names a table the user has yet to write
        sc.parse_scenario(tomllib.loads(text), str(path), base_dir=out_dir, default_name=name)
    _write_new_scenario(path, text, out_dir)
    return path


#: A top-level ``name = "..."`` (or '...') line, its comment kept.
_TOP_NAME_LINE = re.compile(r"""^name\s*=\s*(?:"[^"\n]*"|'[^'\n]*')(?P<rest>[ \t]*(?:#[^\n]*)?)$""",
                            re.MULTILINE)


def write_shipped_copy(name: str, shipped: str, out_dir: Path) -> tuple[Path, Path]:
    """Write ``out_dir/<name>.toml``, a copy of the shipped scenario ``shipped`` (its name, with
    or without ``.toml``) whose ``name`` key says ``name``; refuses to overwrite, checks that the
    copy loads.  Returns ``(the new file, the shipped file)``."""
    from cosim.paths import SCENARIOS_DIR

    source = SCENARIOS_DIR / f"{shipped.removesuffix('.toml')}.toml"
    if Path(shipped).name != shipped or not source.is_file():
        names = ", ".join(sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml")))
        raise UserError(f"--from {shipped!r}: not a shipped scenario (expected one of {names})")
    name, path = _new_file_path(name, out_dir)
    text = source.read_text(encoding="utf-8")
    head_end = re.search(r"^\[", text, re.MULTILINE)
    head = text[: head_end.start()] if head_end else text
    named, count = _TOP_NAME_LINE.subn(lambda m: f'name = "{name}"' + m["rest"], head, count=1)
    if count == 0:
        named = f'name = "{name}"\n' + head
    text = named + text[len(head):]
    sc.parse_scenario(tomllib.loads(text), str(path), base_dir=out_dir)
    _write_new_scenario(path, text, out_dir)
    return path, source


if __name__ == "__main__":  # pragma: no cover
    sys.stdout.write(reference_markdown())
