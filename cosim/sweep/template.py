"""``cosim new sweep``: an annotated sweep file over a scenario of the user's.

The template runs as written (two configurations, C.S. and M.E. + C.S., on ten draws of a plant
whose coefficients vary by +-20 % and whose sensor noise is 0-2 nm); every table of the sweep
file is present and explained, the optional ones commented out.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

from cosim.errors import UserError
from cosim.schema import toml_value

__all__ = ["TEMPLATE", "sweep_template", "write_sweep_template"]

#: The template; {name} and {base} are filled in.  Keep it valid for any base scenario that
#: runs the stage's own plant (the checks below load it before it is written).
TEMPLATE = '''\
# A sweep over the scenario {base}; run it with
#   cosim sweep {file} --out results/sweeps/{name}
# Every case is the base scenario with the overrides below, by the dotted keys of the scenario
# file ("plant.b1_scale" is b1_scale of its [plant] table).  Cases: base x configuration x
# grid point x draw.  Each writes one record in results/sweeps/{name}/cases/; running the same
# command again runs only the cases that are missing or failed.
name = "{name}"
# The base scenario, relative to this file (or a list of them).
base = {base}
# "lti": the in-process plant (fast); "fmu": the plant FMU (needed by a plant FMU of your own).
plant = "{plant}"
seed = 1                        # seed of the [random] draws (each key draws on its own)
count = 10                      # draws: the cases of each configuration and grid point

[set]                           # overrides of every case
"outputs.plot" = false          # a plot per case is seldom wanted in a sweep

# [grid]                        # lists: each combination of their values is a grid point
# "control.horizon_samples" = [10, 20, 30]

[random]                        # one distribution a key: uniform = [low, high],
                                # normal = [mean, std], integers = [low, high] (both ends),
                                # choice = [a, b, ...]; relative_uniform / relative_normal
                                # multiply the base scenario's value by 1 + draw
"plant.b1_scale" = {{relative_uniform = [-0.2, 0.2]}}
"plant.b0_scale" = {{relative_uniform = [-0.2, 0.2]}}
"plant.a1_scale" = {{relative_uniform = [-0.2, 0.2]}}
"plant.a0_scale" = {{relative_uniform = [-0.2, 0.2]}}
"plant.noise_std_um" = {{uniform = [0.0, 0.002]}}
"plant.noise_seed" = {{integers = [0, 2147483647]}}

# Configurations to compare, each a table of overrides; draw j is the same plant in every
# configuration (common random numbers).
[configurations."C.S."]
"control.mode" = "switching"
"estimation.enabled" = false

[configurations."M.E. + C.S."]
"control.mode" = "switching"
"estimation.enabled" = true
'''


def sweep_template(name: str, base: str, plant: str = "lti") -> str:
    """The text of a sweep file ``name`` over the scenario ``base`` (a path relative to it),
    on the ``plant`` kind (``lti`` or ``fmu``)."""
    return TEMPLATE.format(name=name, base=toml_value(base), plant=plant, file=f"{name}.toml")


def _base_path(base: str, out_dir: Path) -> str:
    """``base`` as the sweep file will name it: relative to ``out_dir``, with forward slashes."""
    path = Path(base)
    if path.is_dir():
        raise UserError(f"--base {base!r}: is a folder; expected a scenario file (.toml)")
    if not path.is_file():
        from cosim.paths import SCENARIOS_DIR

        hint = ""
        if (SCENARIOS_DIR / f"{path.name.removesuffix('.toml')}.toml").is_file():
            hint = (f"; to sweep the shipped {path.stem}, copy it first: cosim new scenario "
                    f"mine --from {path.stem}, then --base mine.toml")
        raise UserError(f"--base {base!r}: no such scenario file{hint}")
    relative = Path(os.path.relpath(path.resolve(), out_dir.resolve())).as_posix()
    try:
        relative.encode("utf-8")
    except UnicodeEncodeError:  # bytes that are not UTF-8, kept as surrogates: TOML has no way
        raise UserError(f"--base {base!r}: its path is not UTF-8, which a TOML file cannot "
                        "name (rename it)") from None
    return relative


def write_sweep_template(name: str, base: str, out_dir: Path) -> Path:
    """Write ``out_dir/<name>.toml`` (refusing to overwrite), a sweep over the scenario file
    ``base``, after checking that it loads as a sweep file (its every case validated)."""
    from cosim.loop.scenario import load_scenario, plain_fmu_plant
    from cosim.loop.scenario_docs import _new_file_path, _write_new_scenario
    from cosim.sweep.plan import resolve_cases
    from cosim.sweep.spec import parse_sweep

    name, path = _new_file_path(name, out_dir, what="sweep")
    relative = _base_path(base, out_dir)
    plant_spec = load_scenario(Path(base)).plant
    if plain_fmu_plant(plant_spec):
        raise UserError(f"--base {base!r}: its plant FMU has an interface of its own "
                        "(plant.fmu_input / fmu_output) and keeps its own parameters, while the "
                        "template draws pzt_stage's coefficients and noise (write the [random] "
                        "table over keys of yours: docs/sweeps.md)")
    text = sweep_template(name, relative, "fmu" if plant_spec.fmu_path is not None else "lti")
    try:
        resolve_cases(parse_sweep(tomllib.loads(text), path))
    except UserError as error:
        raise UserError(f"--base {base!r}: the template does not apply to it: {error}") from None
    _write_new_scenario(path, text, out_dir)
    return path
