"""Locations of the data the toolchain ships (``models/``, ``scenarios/``, ``fmus/``) and of its
build output.

The repository keeps the three data folders at its top level, where a reader sees them.  A
wheel carries them as package data in the installed package's ``_data`` folder (``setup.py``
copies them at build time), read here with :mod:`importlib.resources`; a source checkout (an
editable install, or Python run from the repository) reads them in place.  Either way every
command works from any working directory.

Build output (FMUs built on demand) goes to ``build/`` of a checkout, and for an installed
package to the user's cache folder (``$COSIM_CACHE_DIR``, else ``$XDG_CACHE_HOME/cosim``, else
``~/.cache/cosim``): an installed package never writes into its own folder.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from cosim.errors import UserError

__all__ = [
    "BUILD_DIR_ENV", "BUILD_ROOT", "DATA_FOLDERS", "FMU_SOURCES_DIR", "INSTALLED",
    "MODELS_DIR", "PLANTS_FILE", "PROJECT_ROOT", "SCENARIOS_DIR", "SWEEPS_DIR", "build_root",
    "resolve_shipped", "resolve_shipped_argument", "unused_local_file",
]

#: The data folders a wheel ships in its ``_data`` folder (``setup.py`` lists the same).
DATA_FOLDERS = ("models", "scenarios", "fmus")

_PACKAGED = Path(str(resources.files("cosim"))) / "_data"
#: True for a wheel install (data in the package's ``_data``), False for a source checkout.
INSTALLED = _PACKAGED.is_dir()

#: The folder that holds ``models/``, ``scenarios/`` and ``fmus/``: the repository root of a
#: checkout, the package's ``_data`` folder when installed.
PROJECT_ROOT = _PACKAGED if INSTALLED else Path(__file__).resolve().parent.parent
MODELS_DIR = PROJECT_ROOT / "models"
SCENARIOS_DIR = PROJECT_ROOT / "scenarios"
SWEEPS_DIR = SCENARIOS_DIR / "sweeps"
FMU_SOURCES_DIR = PROJECT_ROOT / "fmus"

PLANTS_FILE = MODELS_DIR / "plants.toml"


def _cache_dir() -> Path:
    if os.environ.get("COSIM_CACHE_DIR"):
        return Path(os.environ["COSIM_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "cosim"


def _default_build_root() -> Path:
    """``build/`` of a checkout; the user cache when installed, from the environment as it is
    now (``$COSIM_CACHE_DIR`` set in-process after the import counts)."""
    return _cache_dir() if INSTALLED else PROJECT_ROOT / "build"


def __getattr__(name: str):
    """:data:`BUILD_ROOT`, where FMUs built on demand are kept (``build/`` of a checkout, the
    user cache when installed), computed when read (PEP 562), as :func:`build_root` does."""
    if name == "BUILD_ROOT":
        return _default_build_root()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: Set to a folder, it replaces :data:`BUILD_ROOT` (a test run points it at a temporary folder).
BUILD_DIR_ENV = "COSIM_BUILD_DIR"


def build_root() -> Path:
    """The folder of build caches: ``$COSIM_BUILD_DIR`` when set, else :data:`BUILD_ROOT`; both
    read from the environment when called."""
    override = os.environ.get(BUILD_DIR_ENV)
    return Path(override) if override else _default_build_root()


def resolve_shipped(argument: str, folder: Path, what: str = "scenario") -> Path:
    """The file a command-line argument names: a path, or one of the shipped files.

    Tried in order: ``argument`` as a path (relative to the working directory); the same
    relative path under :data:`PROJECT_ROOT` (so ``scenarios/square_cs.toml`` works from any
    folder); a bare name in ``folder``, with or without ``.toml`` (``square_cs``).

    Parameters
    ----------
    argument : str
        What the user typed.
    folder : Path
        The shipped folder a bare name refers to (:data:`SCENARIOS_DIR`, :data:`SWEEPS_DIR`).
    what : str
        Named in the error message.

    Raises
    ------
    UserError
        When none of these is a file; the message says what ``argument`` is instead (a
        folder, a device, a broken link) or lists the shipped names.
    """
    given = Path(argument)
    candidates = [given]
    if not given.is_absolute():
        candidates.append(PROJECT_ROOT / given)
        if given.parent == Path("."):
            candidates += [folder / given.name, folder / f"{given.name}.toml"]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    from cosim.files import broken_link

    problem = broken_link(given)  # a link to a missing target, or a loop of links
    if problem is not None:
        raise UserError(f"{argument}: {problem}; expected a {what} TOML file")
    if given.is_dir():
        raise UserError(f"{argument}: is a folder; expected a {what} TOML file")
    if given.exists():
        raise UserError(f"{argument}: is not a regular file (a device, pipe or socket); "
                        f"expected a {what} TOML file")
    shipped = ", ".join(sorted(p.stem for p in folder.glob("*.toml")))
    local = given.with_name(given.name + ".toml")
    if given.suffix != ".toml" and local.is_file():
        raise UserError(f"{argument}: no such {what} file, nor a shipped {what}; {local} is here "
                        f"(a path needs its .toml: name it {local})")
    raise UserError(f"{argument}: no such {what} file (neither a path nor a shipped {what}; "
                    f"shipped: {shipped})")


def resolve_shipped_argument(path, folder: Path, what: str, function: str) -> Path:
    """:func:`resolve_shipped` for the ``path`` argument of a Python entry point
    (``load_scenario``, ``load_sweep``): a ``str`` or ``os.PathLike``, else an
    :class:`~cosim.errors.ArgumentTypeError` naming ``function``."""
    from cosim.errors import require_type

    require_type(path, (str, os.PathLike), function, "path",
                 f"a {what} file path or a shipped {what}'s name (str or pathlib.Path)")
    resolved = resolve_shipped(os.fspath(path), folder, what)
    local = unused_local_file(os.fspath(path), resolved)
    if local is not None:  # as the CLI's note: a user's copy the bare name does not load
        import warnings

        warnings.warn(f"{function}({os.fspath(path)!r}) is the shipped {what} {resolved.name}; "
                      f"the {local} here is not used (pass {str(local)!r} to load it)",
                      UserWarning, stacklevel=3)
    return resolved


def unused_local_file(argument: str, resolved: Path) -> Path | None:
    """The working folder's ``<argument>.toml`` when the bare name ``argument`` resolved to
    another file (the shipped one): a user's own copy that the name does not run."""
    given = Path(argument)
    if given.is_absolute() or given.parent != Path(".") or given.suffix == ".toml":
        return None
    local = Path(f"{argument}.toml")
    if local.is_file() and local.resolve() != Path(resolved).resolve():
        return local
    return None
