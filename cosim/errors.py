"""The one exception type for a user's mistake.

Anything a user can get wrong (a file, a key, a value, an option) raises :class:`UserError`
with a message naming *where* (file, entry or key) and *what was expected*.  The CLI prints that
message on stderr and exits with status 2; it never shows a traceback for a ``UserError``.
"""

__all__ = [
    "ArgumentTypeError", "ArgumentValueError", "EXTRAS", "UserError", "exit_status_of",
    "import_optional", "require_extra", "require_type",
]


class UserError(Exception):
    """Bad input from the user: the message says what was wrong and where."""

    exit_code = 2


class ArgumentTypeError(UserError, TypeError):
    """An argument of a Python entry point of the wrong type (a ``TypeError`` too): the message
    names the function, the argument and what it takes."""


class ArgumentValueError(UserError, ValueError):
    """An argument of a Python entry point of the right type but not one of the values it takes
    (a ``ValueError`` too): the message names the function, the argument and the choices."""


def require_type(value, types, function: str, argument: str, expected: str) -> None:
    """Refuse ``value`` unless it is an instance of ``types``: an :class:`ArgumentTypeError`
    ``function(argument=...): expected EXPECTED, got TYPE``."""
    import reprlib

    if not isinstance(value, types):
        raise ArgumentTypeError(f"{function}({argument}={reprlib.repr(value)}): expected "
                                f"{expected}, got {type(value).__name__}")


#: The optional parts of the toolchain: ``pip install 'cosim[EXTRA]'`` brings each.
EXTRAS = {
    "train": "training and exporting the XGBoost estimators (cosim train, cosim export onnx, "
             "estimator = \"xgb\")",
    "dask": "sweeps on a Dask cluster (cosim sweep --dask)",
    "libcosim": "running SSP archives with libcosim",
}


#: Distribution names where they differ from the module's.
_PACKAGE_OF_MODULE = {"sklearn": "scikit-learn", "xgboost": "xgboost-cpu",
                      "distributed": "distributed"}


def import_optional(module: str, extra: str):
    """Import an optional library, or raise a :class:`UserError` naming the extra to install.

    Parameters
    ----------
    module : str
        The module to import (``"xgboost"``, ``"distributed"``, ...).
    extra : str
        The key of :data:`EXTRAS` whose install brings it.
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        missing = (exc.name or module).split(".")[0]
        package = _PACKAGE_OF_MODULE.get(missing, missing)
        raise UserError(
            f"{EXTRAS[extra]} needs the optional package {package!r}, which is not installed; "
            f"install it with: pip install 'cosim[{extra}]' (from a clone of the repository, "
            f"in its folder: pip install '.[{extra}]')"
        ) from None


def require_extra(extra: str) -> None:
    """Check that every library of an extra imports (before a long command starts)."""
    for module in _MODULES_OF_EXTRA[extra]:
        import_optional(module, extra)


_MODULES_OF_EXTRA = {
    "train": ("xgboost", "sklearn", "onnxmltools"),
    "dask": ("distributed",),
    "libcosim": ("libcosimpy",),
}


def exit_status_of(main, program: str) -> int:
    """``main()``'s exit status, a :class:`UserError` printed as ``program: error: message`` on
    stderr with status 2 (no traceback), as the CLI does: for the benchmark and example scripts.
    """
    import sys

    try:
        return main()
    except UserError as exc:
        print(f"{program}: error: {exc}", file=sys.stderr)
        return exc.exit_code
