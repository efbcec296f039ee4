"""The ``cosim`` command line: one parser, every command.

Each command is a pair of functions here: ``_<command>_options(parser)`` adds its options and
``_<command>(args) -> int`` does the work by calling the library, whose modules it imports
inside its own body (so ``cosim --help`` loads none of them, and the library carries no
argparse).  The commands are listed in :data:`COMMANDS`, in the order of ``cosim --help``.

Exit status: 0 on success, 2 on bad usage or bad input (:class:`cosim.errors.UserError`), with
one clear message on stderr and never a traceback for a user's mistake.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Callable, NamedTuple

from cosim import __version__
from cosim.errors import UserError

#: The plant implementations a run can use (the scenario schema checks the same names).
PLANT_KINDS = ("fmu", "lti")


#: Largest ``--seed`` (the scenario seeds' range, 32-bit signed as in the FMUs).
SEED_MAX = 2**31 - 1
#: Most held-out windows of ``cosim export onnx``'s parity check (each 1000 samples, 8 KB).
PARITY_WINDOWS_MAX = 100_000


def _seed(text: str) -> int:
    """argparse type of ``--seed``: an integer 0 .. :data:`SEED_MAX`."""
    expected = f"expected an integer 0..{SEED_MAX}"
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: {expected}") from None
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"{text!r}: {expected}")
    return value


def _path(text: str) -> str:
    """argparse type of an argument that names a file or folder to read or write: an empty one
    is refused (as a path it meant the working folder, so that ``--json ""`` or
    ``cosim run ""`` was blamed on ``.``, or on no name at all)."""
    if text == "":
        raise argparse.ArgumentTypeError("is empty; expected a path")
    return text


def _file_path(text: str) -> Path:
    """:func:`_path` as a :class:`~pathlib.Path`."""
    return Path(_path(text))


def _named_file(argument: str, folder: Path, what: str = "scenario",
                others: tuple[str, ...] = ()) -> Path:
    """The file a command's argument names (:func:`cosim.paths.resolve_shipped`), with a note
    on stderr when a bare name runs the shipped file while the working folder holds a file of
    that name with ``.toml`` (unless ``others``, the command's other arguments, name it)."""
    from cosim.paths import resolve_shipped, unused_local_file

    resolved = resolve_shipped(argument, folder, what)
    local = unused_local_file(argument, resolved)
    if local is not None and not any(os.path.abspath(o) == os.path.abspath(local) for o in others):
        print(f"cosim: note: {argument} is the shipped {what} {resolved.name}; the {local} "
              f"here is not used (name it {local} to run it)", file=sys.stderr)
    return resolved


def _design_options(parser) -> None:
    """Options of ``cosim design``."""

    parser.add_argument("--json", metavar="PATH", type=_file_path, help="write the summary as JSON")
    parser.add_argument("--update-shipped", action="store_true",
                        help="write the summary into the shipped models/design.json instead (a "
                             "source checkout only; the file is tracked by git)")
    parser.add_argument(
        "--plants", metavar="PATH", type=_file_path,
        help="plant file (default: the shipped models/plants.toml, not a file of the working "
             "folder)",
    )
    parser.add_argument(
        "--design-inputs",
        metavar="PATH",
        type=_file_path,
        help="weights, published PIs, pre-compensator settings (default: the shipped "
             "models/design.toml)",
    )
    parser.add_argument("--seed", type=_seed, default=0, help="seed of the PI reduction (default 0)")
    parser.add_argument(
        "--gamma-factor",
        type=float,
        default=None,
        help="loop-shaping level gamma / gamma_min, > 1 (default 1.001, near the optimum)",
    )
    parser.add_argument(
        "--estimate",
        type=int,
        metavar="N",
        help="identified plant (1-based) used as the sample estimate of the adaptation "
        "(default: the one farthest from G0)",
    )


#: The largest ``--gamma-factor`` taken: far above any useful level (the synthesis tends to its
#: limit long before), and far below where gamma squared overflows.
MAX_GAMMA_FACTOR = 1e6


def _design(args) -> int:
    """Compute, print the tables, and write ``--json`` if asked.

    A plant outside a PI's nu-gap guarantee is a warning on stderr; a published PI that does not
    stabilise a plant (continuous or sampled) is an error on stderr and exit status 1, after the
    tables and the ``--json`` (which records it; ``--update-shipped`` then writes nothing).
    """
    from cosim.design.summary import (format_tables, reduced_unstable_messages,
                                      reduction_edge_messages, robustness_messages,
                                      summary_json)
    from cosim.files import check_file_replaceable, check_writable_folder, write_owned_bytes

    from cosim.design.inputs import load_design_inputs
    from cosim.plant.data import load_plant_set

    if args.gamma_factor is not None and not 1.0 < args.gamma_factor <= MAX_GAMMA_FACTOR:
        raise UserError(f"--gamma-factor {args.gamma_factor!r}: expected a number > 1 and at most "
                        f"{MAX_GAMMA_FACTOR:g} (gamma / gamma_min; 1.001 to 1.2 is usual)")
    if args.update_shipped:
        args.json = _shipped_models_dir(args, "json") / "design.json"
    if args.json is not None and not Path(args.json).parent.is_dir():
        raise UserError(f"--json {args.json}: folder {Path(args.json).parent} does not exist")
    if args.json is not None:
        check_file_replaceable(args.json, "--json", shipped=args.update_shipped)  # now, not after
        try:
            check_writable_folder(Path(args.json).parent)
        except UserError as exc:
            raise UserError(f"--json {args.json}: {exc}") from None
    plants = load_plant_set(args.plants)
    inputs = load_design_inputs(args.design_inputs)
    if args.estimate is not None:
        try:
            plants.by_index(args.estimate)
        except UserError as exc:
            raise UserError(f"--estimate {args.estimate}: {exc}") from None
    summary = _computed_design(plants, inputs, args)
    text = summary_json(summary) if args.json is not None else None
    print(format_tables(summary), end="")
    unstable, outside = robustness_messages(summary)
    for line in outside + reduction_edge_messages(summary) + reduced_unstable_messages(summary):
        print(f"cosim: warning: {line}", file=sys.stderr)
    if unstable and args.update_shipped:
        text = None  # the shipped design is never one that is unstable on its plants
        print(f"cosim: note: {args.json} not rewritten: the bank is unstable on these plants",
              file=sys.stderr)
    if text is not None:
        write_owned_bytes(args.json, text.encode("utf-8"), "--json", shipped=args.update_shipped)
        print(f"\nwrote {args.json}")
    for line in unstable:
        print(f"cosim: error: the published bank is {line}", file=sys.stderr)
    if unstable and args.plants is not None and not reduced_unstable_messages(summary):
        print("cosim: note: the exit status follows the published bank; the reduced PIs (pi), "
              "the bank a scenario's control.design_file of this design runs, stabilise every "
              "plant", file=sys.stderr)
    return 1 if unstable else 0


def _computed_design(plants, inputs, args):
    """The design summary, with numpy's floating-point faults and the libraries' runtime
    warnings raised, not warned: a plant or a weight the synthesis cannot handle numerically
    (coefficients of 1e300, say, or a b1 of 1e-20 that the adaptation divides by) is one
    message naming both files, not warnings and a traceback."""
    import warnings

    import numpy as np
    from scipy.signal import BadCoefficients

    from cosim.design.summary import compute_design_summary

    try:
        with np.errstate(over="raise", invalid="raise", divide="raise"), \
                warnings.catch_warnings():
            # scipy's warning that a numerator's leading coefficient is ~0 (below 1e-14), which
            # it then drops: the design of b1 = 1e-20 is that of b1 = 0, and one of 1e-300 fails
            # further on, in one message
            warnings.simplefilter("ignore", BadCoefficients)
            warnings.simplefilter("error", RuntimeWarning)  # scipy's Lyapunov solver's, say
            return compute_design_summary(plants, inputs, gamma_factor=args.gamma_factor,
                                          seed=args.seed, estimate_index=args.estimate)
    except UserError:
        raise
    except (ArithmeticError, ValueError, np.linalg.LinAlgError, RuntimeWarning) as exc:
        raise UserError(f"the design failed numerically on the plants of {plants.source} "
                        f"([nominal] {plants.nominal.name} and {len(plants.identified)} "
                        f"[[identified]]) with the weights of {inputs.source}: "
                        f"{type(exc).__name__}: {exc} (expected coefficients of a physical "
                        "stage, as in the shipped models/plants.toml)") from None


def _train_kalman_xgb(out_dir: Path, seed: int, quick: bool, shipped: bool) -> int:
    from cosim.estimators.kalman_xgb_training import (CORRECTION_FILE, CORRECTION_REPORT,
                                                      train_kalman_xgb)

    report = train_kalman_xgb(out_dir, seed, quick=quick, progress=True, shipped=shipped)
    names = ("b1", "b0", "a1", "a0")
    print(f"{report['runs_train']} training runs ({report['rows_train']} blocks), "
          f"{report['runs_valid']} validation runs ({report['rows_valid']} blocks); rounds "
          f"{report['rounds']}, blend {report['blend']:g}")
    for label, key in (("filter alone", "valid_rms_log_error_filter"),
                       ("trees added in full", "valid_rms_log_error_trees_unfused"),
                       ("trees fused with the filter's P (shipped)", "valid_rms_log_error_corrected")):
        print(f"validation RMS log error, {label}: " + ", ".join(
            f"{n} {v:.4f}" for n, v in zip(names, report[key])))
    print(f"ONNX vs native: {report['parity_max_abs_log']:.2g} (log units)")
    print(f"\nwrote {out_dir / CORRECTION_FILE}, {out_dir / CORRECTION_REPORT}")
    return 0


#: Where ``cosim train`` and ``cosim export onnx`` write unless told otherwise (working directory).
BUILD_MODELS_DIR = Path("build") / "models"


def _models_out_options(parser, what: str) -> None:
    """``--out`` and ``--update-shipped`` of the commands that write estimator files."""
    parser.add_argument("--out", default=None, metavar="DIR",
                        help=f"output folder for {what} (default: {BUILD_MODELS_DIR})")
    parser.add_argument("--update-shipped", action="store_true",
                        help="write into the shipped models/ folder instead (a source checkout "
                             "only; the files are tracked by git)")


def _shipped_models_dir(args, option: str) -> Path:
    """The shipped ``models/`` folder for ``--update-shipped`` (refused beside ``--<option>``,
    and in an installed package)."""
    from cosim.paths import INSTALLED, MODELS_DIR

    if getattr(args, option) is not None:
        raise UserError(f"--{option} and --update-shipped exclude each other")
    if INSTALLED:
        raise UserError(f"--update-shipped: {MODELS_DIR} belongs to the installed package; "
                        "update the shipped models in a source checkout")
    return MODELS_DIR


def _models_out_dir(args) -> Path:
    """The folder ``--out`` / ``--update-shipped`` name, refused when it cannot be written."""
    if args.update_shipped:
        return _shipped_models_dir(args, "out")
    out_dir = Path(args.out) if args.out is not None else BUILD_MODELS_DIR
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out {out_dir}: exists and is not a folder; expected a folder")
    return out_dir


def _train_options(parser) -> None:
    _models_out_options(parser, "the XGBoost bundles and the training report")
    parser.add_argument("--seed", type=_seed, default=0, help="seed of all data and training (0)")
    parser.add_argument("--quick", action="store_true",
                        help="reduced data and grid (for tests; not the shipped artifacts)")
    parser.add_argument("--kalman-xgb", action="store_true",
                        help="train only the XGBoost correction of the Kalman filter on "
                             "closed-loop runs (estimator_kalman_xgb.onnx, kalman_xgb_training.json)")


def _check_outputs(out_dir: Path, names, shipped: bool = False) -> None:
    """Refuse now, not after the work, a file of these names in ``out_dir`` that the toolchain
    did not write (:func:`cosim.files.check_file_replaceable`; the shipped ``models/`` folder
    only with ``shipped``, ``--update-shipped``)."""
    from cosim.files import check_file_replaceable

    for name in names:
        check_file_replaceable(out_dir / name, shipped=shipped)


def _fmi_version_of(fmu: Path) -> str | None:
    """The FMI version of an FMU file already at ``fmu`` (None when there is none, or it does
    not read as an FMU)."""
    if not fmu.is_file():
        return None
    try:
        from fmpy import read_model_description

        return read_model_description(str(fmu), validate=False).fmiVersion
    except Exception:  # noqa: BLE001 - a file that is no FMU: nothing to say about it
        return None


def _replaced_note(fmu: Path, earlier: str | None, fmi_version: int) -> None:
    """Say so when the export replaced an FMU of the other FMI version: both are named alike,
    so exporting both versions into one folder keeps the second only."""
    if earlier is not None and not earlier.startswith(f"{fmi_version}."):
        print(f"note: this replaced the FMI {earlier} {fmu.name} that was there (both versions "
              "have this name: export each to a folder of its own, --out, to keep both)")


def _train(args) -> int:
    from cosim.estimators import kalman_xgb_training
    from cosim.estimators.training import OUTPUT_FILES, format_table, train_all

    from cosim.errors import require_extra
    from cosim.files import check_writable_folder

    # the arguments first: a wrong one is said before the check of the [train] extra
    if args.kalman_xgb and args.seed > kalman_xgb_training.SEED_MAX:
        raise UserError(
            f"--seed {args.seed}: with --kalman-xgb expected an integer "
            f"0..{kalman_xgb_training.SEED_MAX} (its training scenarios' seeds are "
            f"{kalman_xgb_training.SEED_OFFSET} + {kalman_xgb_training.SEEDS_PER_DRAW} seed "
            f"+ the case, within 0..{SEED_MAX})")
    if args.quick and args.update_shipped:  # the shipped files would become a test's
        raise UserError("--quick and --update-shipped exclude each other: --quick trains on "
                        "reduced data and grid, not the shipped artifacts (run it into --out, "
                        f"default {BUILD_MODELS_DIR})")
    require_extra("train")
    out_dir = _models_out_dir(args)
    _check_outputs(out_dir, kalman_xgb_training.OUTPUT_FILES if args.kalman_xgb else OUTPUT_FILES,
                   args.update_shipped)
    check_writable_folder(out_dir)  # refused now, not after the training
    if args.kalman_xgb:
        return _train_kalman_xgb(out_dir, int(args.seed), bool(args.quick), args.update_shipped)
    summary = train_all(out_dir, int(args.seed), quick=bool(args.quick), progress=True,
                        shipped=args.update_shipped)
    print(format_table(summary))
    print("\nwrote " + ", ".join(str(out_dir / name) for name in OUTPUT_FILES))
    return 0


#: Where a user reads the scenario schema (shown by ``cosim run --help``).
SCENARIO_REFERENCE = "docs/scenarios.md"


def _run_options(parser) -> None:
    parser.epilog = (f"Scenario keys: {SCENARIO_REFERENCE} in the repository, or `python -m "
                     "cosim.loop.scenario_docs` from an install (every key, its unit, default "
                     "and range); `cosim new scenario NAME` writes an annotated template.")
    parser.add_argument("scenarios", nargs="+", metavar="SCENARIO", type=_path,
                        help="scenario TOML file(s), or the name of a shipped scenario "
                             "(square_cs)")
    parser.add_argument("--out", default="results", metavar="DIR",
                        help="output folder (default: results); one sub-folder per scenario")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="override duration_s of every scenario (s)")
    parser.add_argument("--plant", choices=PLANT_KINDS, default=None,
                        help="override plant.kind (default: the scenario's, fmu unless set)")
    parser.add_argument("--fmi-version", type=int, choices=(2, 3), default=None,
                        help="FMI version of the FMUs built for the run: the plant FMU and, "
                             "with --controller fmu, the controller FMU (default: 2)")
    parser.add_argument("--controller", choices=("python", "fmu"), default="python",
                        help="the Python supervisor (default) or the controller FMU in the "
                             "loop (C.S., and M.E. + C.S. with the estimator and guard in C, "
                             "Cpre too)")


class _Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C: stop, remove temporary output, keep old results."""


def _raise_terminated(signum, frame):  # noqa: ARG001 - signal handler signature
    raise _Terminated()


def _run_summary(metrics: dict) -> str:
    parts = []
    for key, label, unit in (("rmse_um", "RMSE", "um"), ("max_abs_error_um", "max|e|", "um"),
                             ("overshoot_pct", "overshoot", "%"),
                             ("phase_lag_deg", "lag", "deg")):
        if metrics.get(key) is not None:
            parts.append(f"{label} {metrics[key]:.4g} {unit}")
    parts.append(f"switches {metrics['switch_count']}")
    return ", ".join(parts)


def _run(args) -> int:
    from cosim.files import check_replaceable
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.loop.notes import estimator_failure_note, run_notes
    from cosim.loop.runner import simulate, write_results

    from cosim.paths import SCENARIOS_DIR

    scenarios = []
    for path in args.scenarios:
        scenario = load_scenario(_named_file(path, SCENARIOS_DIR, others=tuple(args.scenarios)))
        overrides = {}
        if args.duration is not None:
            overrides["duration_s"] = args.duration
        if args.plant is not None:
            overrides["plant.kind"] = args.plant
        if overrides:
            scenario = with_overrides(scenario, overrides)
        scenarios.append(scenario)
    names = [s.name for s in scenarios]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise UserError(f"scenario name(s) {duplicates} given twice: each writes DIR/<name>/")
    fmi_version = 2 if args.fmi_version is None else args.fmi_version
    if args.fmi_version is not None and args.controller != "fmu" and not any(
            s.plant.kind == "fmu" and s.plant.fmu_path is None for s in scenarios):
        # an option that changes nothing is a mistake, not something to ignore
        raise UserError(f"--fmi-version {args.fmi_version}: this run builds no FMU (every "
                        "scenario's plant is the in-process LTI plant or an FMU of your own, "
                        "plant.fmu_path, and the controller is Python's); drop the option, or "
                        "run the toolchain's plant FMU (--plant fmu) or the controller FMU "
                        "(--controller fmu)")
    from cosim.loop.own_design import plant_slots_problem

    for scenario in scenarios:  # refused now, not after the first runs
        check_replaceable(Path(args.out) / scenario.name)
        slots = plant_slots_problem(scenario)
        if slots is not None:
            raise UserError(slots)
        if args.controller == "fmu":  # what the C controller does not do
            from cosim.interop.controller_fmu import design_from_scenario

            design_from_scenario(scenario, delay_compensation=scenario.delay_compensation)
    from cosim.loop.own_design import published_bank_note

    status = 0
    for scenario in scenarios:
        bank_note = published_bank_note(scenario)
        if bank_note is not None:
            print(f"cosim: note: {scenario.name}: {bank_note}", file=sys.stderr)
        result = simulate(scenario, progress=True, fmi_version=fmi_version,
                          controller_kind=args.controller,
                          warn_failures=False)  # noted below, complete or not
        folder = write_results(result, args.out)
        if result.complete:
            print(f"{scenario.name}: {_run_summary(result.metrics)} -> {folder}")
            for note in run_notes(result):
                print(f"cosim: note: {scenario.name}: {note}", file=sys.stderr)
        else:
            print(f"cosim: {scenario.name}: {result.message}; incomplete results in "
                  f"{folder}", file=sys.stderr)
            failures = estimator_failure_note(result)  # simulate's own warning is off above
            if failures is not None:
                print(f"cosim: note: {scenario.name}: {failures}", file=sys.stderr)
            status = 1
    return status


def _report_options(parser) -> None:
    from cosim.paths import SCENARIOS_DIR

    parser.add_argument("--out", default=None, metavar="DIR",
                        help="report folder (default: report, and drift with --suite drift: "
                             "the two reports do not replace each other); replaced only when "
                             "complete")
    parser.add_argument("--quick", action="store_true",
                        help="CI: shortened runs on the in-process LTI plant (--suite study)")
    parser.add_argument("--scenarios", default=None, metavar="DIR", type=_path,
                        help=f"folder of <input>_<configuration>.toml (default: the shipped "
                             f"ones, {SCENARIOS_DIR.name}/)")
    parser.add_argument("--estimator", default=None, metavar="NAME",
                        help="override estimation.estimator of the M.E. runs (e.g. rls)")
    parser.add_argument("--design-json", default=None, metavar="PATH", type=_path,
                        help="design summary to quote (default: the shipped models/design.json)")
    parser.add_argument("--suite", choices=("study", "drift"), default="study",
                        help="study (default): the study's scenarios, report.md and table2.json; "
                             "drift: the drift suite (scenarios/drift/suite.toml) in C.S., "
                             "M.E. + C.S. and oracle M.E. + C.S.: estimation.json, "
                             "estimation.md, estimation.png")
    parser.add_argument("--suite-file", default=None, metavar="PATH", type=_path,
                        help="with --suite drift: another suite file")
    parser.add_argument("--plant", choices=("fmu", "lti"), default=None,
                        help="with --suite drift: override plant.kind of every run")


def _report(args) -> int:
    from cosim.estimators.registry import ESTIMATOR_NAMES
    from cosim.files import check_replaceable
    from cosim.paths import SCENARIOS_DIR
    from cosim.report import design_document, is_full_report, run_all, write_report

    if args.estimator is not None and args.estimator not in ESTIMATOR_NAMES:
        raise UserError(f"--estimator {args.estimator!r}: expected one of "
                        f"{', '.join(ESTIMATOR_NAMES)}")
    # an option of the other suite is a mistake, not something to ignore
    other = (("--scenarios", args.scenarios), ("--design-json", args.design_json),
             ("--quick", args.quick or None)) if args.suite == "drift" else (
        ("--suite-file", args.suite_file), ("--plant", args.plant))
    given = [name for name, value in other if value is not None]
    if given:
        applies = "--suite study" if args.suite == "drift" else "--suite drift"
        verb = "applies" if len(given) == 1 else "apply"
        raise UserError(f"{', '.join(given)}: {verb} only with {applies} (this is --suite "
                        f"{args.suite})")
    if args.out is None:
        args.out = "drift" if args.suite == "drift" else "report"
    if args.suite == "drift":
        return _report_drift(args)
    scenarios_dir = Path(args.scenarios) if args.scenarios is not None else SCENARIOS_DIR
    if not scenarios_dir.is_dir():
        raise UserError(f"{scenarios_dir}: no such scenario folder")
    design_json = None if args.design_json is None else Path(args.design_json)
    design_document(design_json)  # refused now, not after every run
    out_dir = check_replaceable(Path(args.out))
    if args.quick and is_full_report(out_dir / "report.md"):  # said before the runs: Ctrl-C keeps it
        print(f"cosim: note: the quick report will replace the full one in {out_dir} (give --out "
              "another folder to keep both)", file=sys.stderr)
    start = time.perf_counter()
    runs = run_all(scenarios_dir, args.quick, args.estimator)
    folder = write_report(runs, out_dir, design_json, args.quick,
                          args.estimator, time.perf_counter() - start, scenarios_dir)
    incomplete = [r.result.scenario.name for r in runs if not r.result.complete]
    print(f"report: {folder / 'report.md'} and {folder / 'table2.json'} "
          f"({len(runs)} runs{', INCOMPLETE: ' + ', '.join(incomplete) if incomplete else ''})")
    return 1 if incomplete else 0


def _report_drift(args) -> int:
    """``cosim report --suite drift``: the drift suite's estimation.json, .md and .png."""
    from cosim.drift import SUITE_FILE, load_suite, run_suite, write_suite_report
    from cosim.files import check_replaceable

    suite = load_suite(args.suite_file or SUITE_FILE)
    out_dir = check_replaceable(Path(args.out))  # refused now, not after every run
    doc = run_suite(suite, args.estimator, args.plant,
                    progress=lambda line: print(line, file=sys.stderr))
    folder = write_suite_report(doc, out_dir)
    summary = doc["summary"]
    print(f"report: {folder / 'estimation.json'} ({summary['cases']} cases; recovery target met "
          f"on {summary['recovery_met']} of {summary['recovery_cases']}, within 2 % of the worse "
          f"of C.S. and the oracle on {summary['worse_met']} of {summary['cases']})")
    return 0


def _sweep_options(parser) -> None:
    parser.add_argument("sweep", metavar="SWEEP.toml", type=_path,
                        help="the sweep file, or the name of a shipped sweep (monte_carlo)")
    parser.add_argument("--out", metavar="DIR", default=None,
                        help="output folder (default results/sweeps/<sweep name>)")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="local worker processes (default: the usable CPUs)")
    parser.add_argument("--dask", default=None, metavar="ADDRESS|local:N",
                        help="run on a Dask cluster: a scheduler address (tcp://host:8786) or "
                             "local:N to start a LocalCluster of N processes on 127.0.0.1")
    parser.add_argument("--plant", choices=PLANT_KINDS, default=None,
                        help="override the sweep file's plant implementation")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _sweep(args) -> int:
    from dataclasses import replace

    from cosim.errors import require_extra
    from cosim.files import removed_if_left_empty
    from cosim.paths import SWEEPS_DIR
    from cosim.sweep import load_sweep, resolve_cases
    from cosim.sweep.executors import check_executor_options
    from cosim.sweep.summary import result_files

    check_executor_options(args.workers, args.dask)  # before any folder is made
    if args.dask is not None:
        require_extra("dask")
    spec = load_sweep(_named_file(args.sweep, SWEEPS_DIR, "sweep"))
    if args.plant is not None:
        spec = replace(spec, plant_kind=args.plant)
    cases = resolve_cases(spec, progress=not args.no_progress)
    out_dir = Path(args.out) if args.out else Path("results") / "sweeps" / spec.name
    _check_outputs(out_dir, result_files(spec, cases))  # refused now, not after the cases
    with removed_if_left_empty(out_dir):  # the default folder (--out: see _main)
        return _run_sweep(args, spec, cases, out_dir)


def _run_sweep(args, spec, cases, out_dir: Path) -> int:
    """The cases of ``_sweep``, then its tables."""
    from cosim.sweep import run_sweep, summary_markdown, write_results
    from cosim.sweep.executors import make_executor
    from cosim.sweep.run import CaseStore

    from cosim.files import check_writable_folder

    check_writable_folder(out_dir)
    CaseStore(out_dir).check()  # refused before the executor starts
    with make_executor(workers=args.workers, dask=args.dask) as executor:
        n_unique = len({c.case_hash for c in cases})
        print(f"sweep {spec.name}: {len(cases)} cases ({n_unique} distinct scenarios) on "
              f"{executor.description}", file=sys.stderr)
        outcome = run_sweep(cases, out_dir, executor, progress=not args.no_progress)
    if outcome.interrupted:
        stored = outcome.n_skipped + outcome.n_executed
        where = f" in {out_dir / 'cases'}" if stored else ""
        print(f"cosim: sweep interrupted: {stored} of {outcome.n_unique} scenarios stored"
              f"{where}; run the same command again to finish the rest", file=sys.stderr)
        return 130
    summary = write_results(spec, cases, outcome.records, out_dir)
    print(f"sweep {spec.name}: {outcome.n_skipped} already done, {outcome.n_executed} run, "
          f"{summary['n_ok']} ok, {summary['n_failed']} failed -> {out_dir}", file=sys.stderr)
    print(summary_markdown(summary), end="")
    if summary["n_failed"]:
        print(f"cosim: {summary['n_failed']} case(s) failed; see {out_dir / 'cases.csv'}",
              file=sys.stderr)
        return 1
    return 0


def _new_scenario_options(parser) -> None:
    parser.add_argument("name", metavar="NAME", help="scenario name (writes NAME.toml; "
                                                     "NAME.toml means the same)")
    parser.add_argument("--reference", default=None, metavar="KIND",
                        help="reference kind: square, step, ramp, sine, chirp, csv (default "
                             "square)")
    parser.add_argument("--from", dest="from_shipped", default=None, metavar="SHIPPED",
                        help="start from a copy of a shipped scenario (square_cs, "
                             "sine2_me_cs_cpre, ...) instead of the template, renamed NAME")
    parser.add_argument("--out", default=".", metavar="DIR",
                        help="folder for NAME.toml, made if missing (default: the working "
                             "directory)")
    parser.epilog = (f"Every key is explained in {SCENARIO_REFERENCE} (from an install: "
                     "`python -m cosim.loop.scenario_docs`).")


def _note_shipped_name(path: Path) -> None:
    """A note when a new scenario takes a shipped scenario's name: the bare name runs the
    shipped file, and both write results/<name>/."""
    from cosim.paths import SCENARIOS_DIR

    if (SCENARIOS_DIR / path.name).is_file():
        print(f"cosim: note: {path.stem} is also a shipped scenario's name: `cosim run "
              f"{path.stem}` runs the shipped one (run yours as {path}), and both write "
              f"results/{path.stem}/ (choose another name to keep their results apart)",
              file=sys.stderr)


def _new_scenario(args) -> int:
    from cosim.loop.scenario_docs import write_shipped_copy, write_template

    if args.from_shipped is not None:
        if args.reference is not None:
            raise UserError("cosim new scenario: --reference and --from: give one (the copy "
                            "keeps the shipped scenario's reference)")
        path, shipped = write_shipped_copy(args.name, args.from_shipped, Path(args.out))
        print(f"wrote {path} (a copy of the shipped {shipped.stem}); run it with: cosim run "
              f"{path}")
        _note_shipped_name(path)
        return 0
    if args.reference is None:
        args.reference = "square"
    path = write_template(args.name, args.reference, Path(args.out))
    if args.reference == "csv":  # the template names a table it does not write
        from cosim.loop.scenario import REFERENCE

        table = path.parent / next(k.example for k in REFERENCE["csv"].keys if k.name == "path")
        print(f"wrote {path}; write the reference table it names, {table} (rows t_s, r_um from "
              f"t = 0), then run it with: cosim run {path}")
    else:
        print(f"wrote {path}; run it with: cosim run {path}")
    _note_shipped_name(path)
    return 0


def _new_sweep_options(parser) -> None:
    parser.add_argument("name", metavar="NAME", help="sweep name (writes NAME.toml; NAME.toml "
                                                     "means the same)")
    parser.add_argument("--base", required=True, metavar="SCENARIO", type=_path,
                        help="the scenario file the cases vary (a path; to sweep a shipped "
                             "scenario, copy it first with `cosim new scenario mine --from "
                             "square_cs`)")
    parser.add_argument("--out", default=".", metavar="DIR",
                        help="folder for NAME.toml, made if missing (default: the working "
                             "directory)")
    parser.epilog = "The sweep file's tables are explained in docs/sweeps.md."


def _new_sweep(args) -> int:
    from cosim.sweep.template import write_sweep_template

    path = write_sweep_template(args.name, args.base, Path(args.out))
    print(f"wrote {path}; run it with: cosim sweep {path} --out results/sweeps/{path.stem}")
    return 0


def _export_fmu_options(parser) -> None:
    parser.add_argument("--out", default="build/fmu", metavar="DIR",
                        help="folder for pzt_stage.fmu (default: build/fmu)")
    parser.add_argument("--fmi-version", type=int, choices=(2, 3), default=2,
                        help="FMI version: 2 (FMI 2.0, binaries/linux64) or 3 (FMI 3.0, "
                        "binaries/x86_64-linux); both co-simulation + model exchange "
                        "(default: 2)")
    parser.add_argument("--sanitize", action="store_true",
                        help="test build with -fsanitize=address,undefined")


def _export_fmu(args) -> int:
    from cosim.fmu.build import build_plant_fmu

    from cosim.files import check_writable_folder

    from cosim.fmu.build import FMU_NAME

    _check_outputs(Path(args.out), [FMU_NAME])
    out_dir = check_writable_folder(Path(args.out))  # refused now, not after the compile
    earlier = _fmi_version_of(out_dir / FMU_NAME)
    fmu = build_plant_fmu(out_dir, fmi_version=args.fmi_version, sanitize=args.sanitize,
                          owned=True)
    print(f"wrote {fmu} (FMI {args.fmi_version}.0 co-simulation + model exchange, "
          "validated by fmpy)")
    _replaced_note(fmu, earlier, args.fmi_version)
    if args.sanitize:
        print("note: a sanitizer test build: it loads only with the sanitizer runtime preloaded "
              "(LD_PRELOAD of libasan), so fmpy's simulate_fmu and other importers cannot run "
              "it as it is; export without --sanitize for use elsewhere")
    return 0


def _export_onnx_options(parser) -> None:
    _models_out_options(parser, "the ONNX files")
    parser.add_argument("--models", default=None, metavar="DIR", type=_path,
                        help="folder with the bundles of cosim train (default: the output folder "
                             "when it holds them, else the shipped models/)")
    parser.add_argument("--seed", type=_seed, default=0, help="seed of the parity windows (0)")
    parser.add_argument("--windows", type=int, default=None,
                        help="held-out windows of the parity check (default 10000)")


def _export_onnx(args) -> int:
    from cosim.estimators.export import (KALMAN_RTOL, OUTPUT_FILES, PARITY_RTOL, PARITY_WINDOWS,
                                         build_all, write_models)

    from cosim.errors import require_extra
    from cosim.files import check_writable_folder
    from cosim.paths import MODELS_DIR

    # the arguments first: a wrong one is said before the check of the [train] extra
    windows = PARITY_WINDOWS if args.windows is None else args.windows
    if not 1 <= windows <= PARITY_WINDOWS_MAX:
        raise UserError(f"--windows {windows}: expected an integer 1..{PARITY_WINDOWS_MAX} "
                        "(each window holds 1000 samples)")
    if args.models is not None:
        models_dir = Path(args.models)
        if not models_dir.is_dir():
            said = "does not exist" if not models_dir.exists() else "is not a folder"
            raise UserError(f"--models {args.models}: {said}; expected the folder of the "
                            "bundles of cosim train (estimator_paper_xgb.json, "
                            "estimator_hybrid_xgb.json)")
    require_extra("train")
    _check_outputs(_models_out_dir(args), OUTPUT_FILES, args.update_shipped)
    out_dir = check_writable_folder(_models_out_dir(args))  # refused now, not after the parity check
    if args.models is None:
        models_dir = out_dir if any(out_dir.glob("estimator_*_xgb.json")) else MODELS_DIR
    models, report = build_all(models_dir, windows, args.seed, progress=True)
    for path in write_models(models, out_dir, shipped=args.update_shipped):
        print(f"wrote {path}")
    print(f"parity on {report['windows']} held-out windows ({report['plausible_windows']} with a "
          f"plausible LS estimate; all windows: LS {report['ls_max_rel_error_all_windows']:.2e}) "
          "(max relative error): "
          f"LS {report['ls_max_rel_error']:.2e}, hybrid {report['hybrid_max_rel_error']:.2e} "
          f"(limit {PARITY_RTOL:g}); paper vs XGBoost {report['paper_max_rel_error']:.2e} "
          f"(float32); Kalman vs float64 reference {report['kalman_max_rel_error']:.2e} "
          f"(limit {KALMAN_RTOL:g}); estimator.onnx (the windowed estimator; the loop's default "
          f"is estimator_kalman.onnx) = {report['default']}")
    return 0


def _export_controller_fmu_options(parser) -> None:
    parser.add_argument("--out", default="build/fmu", metavar="DIR",
                        help="folder for pzt_controller.fmu (default: build/fmu)")
    parser.add_argument("--scenario", default=None, metavar="PATH", type=_path,
                        help="take the control settings, the estimation (M.E. + C.S.), the "
                             "pre-compensator and the reference of this scenario as start "
                             "values (default: the study's settings, reference from the "
                             "input r)")
    parser.add_argument("--fmi-version", type=int, choices=(2, 3), default=2,
                        help="FMI version: 2 (FMI 2.0) or 3 (FMI 3.0), co-simulation (default: 2)")
    parser.add_argument("--delay-compensation", action="store_true",
                        help="start value of the FMU's delay_compensation parameter: on, a "
                             "master that exchanges values after all FMUs have stepped "
                             "reproduces the direct coupling (default: off)")


def _export_controller_fmu(args) -> int:
    import dataclasses

    from cosim.interop.controller_fmu import (FMU_NAME, build_controller_fmu,
                                              coupling_reproduced, default_design,
                                              design_from_scenario)

    if args.scenario is not None:
        from cosim.loop.scenario import load_scenario

        from cosim.paths import SCENARIOS_DIR

        design = design_from_scenario(load_scenario(_named_file(args.scenario, SCENARIOS_DIR)),
                                      delay_compensation=args.delay_compensation)
    else:
        design = dataclasses.replace(default_design(),
                                     delay_compensation=args.delay_compensation)
    from cosim.files import check_writable_folder

    _check_outputs(Path(args.out), [FMU_NAME])
    out_dir = check_writable_folder(Path(args.out))  # refused now, not after the compile
    earlier = _fmi_version_of(out_dir / FMU_NAME)
    fmu = build_controller_fmu(out_dir, design, fmi_version=args.fmi_version, owned=True)
    print(f"wrote {fmu} (FMI {args.fmi_version}.0 co-simulation, validated by fmpy)")
    _replaced_note(fmu, earlier, args.fmi_version)
    print(f"coupling: {coupling_reproduced(design.delay_compensation)}")
    return 0


def _export_ssp_options(parser) -> None:
    parser.add_argument("scenario", metavar="SCENARIO", type=_path,
                        help="a C.S. or M.E. + C.S. scenario TOML file (Cpre included), or the name "
                             "of a shipped scenario (square_cs)")
    parser.add_argument("--out", default="build/ssp", metavar="DIR",
                        help="folder for <scenario-name>.ssp (default: build/ssp)")
    parser.add_argument("--no-delay-compensation", action="store_true",
                        help="export the controller without delay compensation: a master "
                             "that exchanges values after all FMUs have stepped then "
                             "reproduces coupling = \"delayed\" (default: compensated, it "
                             "reproduces the direct coupling)")


def _export_ssp(args) -> int:
    from cosim.interop.ssp import expected_master_behaviour, export_ssp
    from cosim.loop.scenario import load_scenario

    compensated = not args.no_delay_compensation
    from cosim.paths import SCENARIOS_DIR

    scenario = load_scenario(_named_file(args.scenario, SCENARIOS_DIR))
    archive = export_ssp(scenario, Path(args.out), delay_compensation=compensated)
    print(f"wrote {archive} (SSP 1.0: SystemStructure.ssd, resources/pzt_stage.fmu, "
          "resources/pzt_controller.fmu)")
    print(f"expected master behaviour: {expected_master_behaviour(compensated)}")
    print(f"fixed step: {scenario.sample_time_s:g} s from 0 to {scenario.duration_s:g} s (the "
          "archive's DefaultExperiment and step annotation, which libcosim follows; fmpy's "
          "simulate_ssp ignores them and its defaults run 1 s at a step of 1/100 of that, "
          "another loop: give them, simulate_ssp(archive, stop_time="
          f"{float(scenario.duration_s)!r}, step_size={float(scenario.sample_time_s)!r}))")
    note = _ssp_coupling_note(scenario, compensated)
    if note is not None:
        print(f"note: {note}")
    return 0


def _ssp_coupling_note(scenario, compensated: bool) -> str | None:
    """What to say when the archive's loop is not the scenario's own (its ``coupling`` and
    ``delay_compensation``): the export's option decides the archive's, not the file."""
    scenario_direct = scenario.coupling == "direct" or scenario.delay_compensation
    if scenario_direct == compensated:
        return None
    own = (f"coupling = \"{scenario.coupling}\""
           + (", delay_compensation = true" if scenario.delay_compensation else ""))
    if compensated:
        return (f"{scenario.source} sets {own}, a loop with one sample of delay; this archive "
                "reproduces the direct loop (the export's default); for the scenario's own "
                "loop, export with --no-delay-compensation")
    return (f"{scenario.source} sets {own}, the direct loop; this archive reproduces "
            "coupling = \"delayed\" (--no-delay-compensation); for the scenario's own loop, "
            "export without it")


class Command(NamedTuple):
    """One command of ``cosim``: its words, its one-line help, its options and its body."""

    words: tuple[str, ...]
    help: str
    options: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


#: Every command, in the order of the workflow (and of ``cosim --help``).
COMMANDS: tuple[Command, ...] = (
    Command(('design',), 'nominal selection, loop-shaping margins, PI reduction and pre-compensators',
            _design_options, _design),
    Command(('train',), 'generate estimator data, grid-search and train the XGBoost estimators, report',
            _train_options, _train),
    Command(('new', 'scenario'), 'write an annotated scenario template NAME.toml (every key, '
            'its default and meaning)', _new_scenario_options, _new_scenario),
    Command(('new', 'sweep'), 'write an annotated sweep file NAME.toml over a scenario of '
            'yours (C.S. against M.E. + C.S. on drawn plants)', _new_sweep_options, _new_sweep),
    Command(('run',), 'run scenario files: timeseries.csv, metrics.json and plot.png per scenario',
            _run_options, _run),
    Command(('report',), "run the study's inputs in every configuration; write report.md, plots, table2.json",
            _report_options, _report),
    Command(('sweep',), 'run many scenarios over grids and seeded random draws, locally or on Dask',
            _sweep_options, _sweep),
    Command(('export', 'fmu'), 'render, compile, package and validate the plant FMU (pzt_stage.fmu)',
            _export_fmu_options, _export_fmu),
    Command(('export', 'onnx'), 'write the estimator ONNX files from the trained models and check their parity',
            _export_onnx_options, _export_onnx),
    Command(('export', 'controller-fmu'), 'render, compile, package and validate the switching-controller FMU',
            _export_controller_fmu_options, _export_controller_fmu),
    Command(('export', 'ssp'), 'write the closed loop (plant FMU + controller FMU) as an SSP archive',
            _export_ssp_options, _export_ssp),
)


_GROUP_HELP = {"export": "export artifacts (FMUs, ONNX, SSP)", "new": "write new input files"}


class _Parser(argparse.ArgumentParser):
    """argparse exits with 2 on bad usage already; keep its message on one line with our prefix."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.print_usage(sys.stderr)
        self.exit(2, f"cosim: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="cosim",
        description="FMU co-simulation toolchain for a switched robust PI loop of a PZT stage.",
    )
    parser.add_argument("--version", action="version", version=f"cosim {__version__}")
    top = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    groups: dict[str, argparse._SubParsersAction] = {}
    for command in COMMANDS:
        words = command.words
        if len(words) == 1:
            sub = top.add_parser(words[0], help=command.help, description=command.help)
        else:
            group_name, leaf = words
            if group_name not in groups:
                group_parser = top.add_parser(group_name, help=_GROUP_HELP[group_name],
                                              description=_GROUP_HELP[group_name])
                groups[group_name] = group_parser.add_subparsers(
                    dest=f"{group_name}_what", metavar="WHAT", parser_class=_Parser
                )
                group_parser.set_defaults(_group_parser=group_parser)  # a bare `cosim export`
            sub = groups[group_name].add_parser(
                leaf, help=command.help, description=command.help
            )
        command.options(sub)
        sub.set_defaults(_run=command.run, _parser=sub)  # _parser: its usage for an error
    return parser


class _GuardedStdout:
    """``sys.stdout`` that survives a closed pipe or a full device: the work goes on.

    The first failed write is remembered and later output discarded (file descriptor 1 is
    pointed at ``/dev/null``, so that the interpreter's last flush cannot fail either);
    :meth:`finish` says so on stderr and turns a success into exit status 1.
    """

    def __init__(self, stream):
        self.stream = stream
        self.error: OSError | None = None

    def _fail(self, exc: OSError) -> None:
        if self.error is None:
            self.error = exc
        try:
            fd = self.stream.fileno()
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, fd)
            os.close(devnull)
        except (OSError, ValueError, AttributeError):
            pass
        except Exception:  # noqa: BLE001 - a test's capture stream has no real descriptor
            pass

    def write(self, text: str) -> int:
        if self.error is None:
            try:
                return self.stream.write(text)
            except OSError as exc:
                self._fail(exc)
        return len(text)

    def flush(self) -> None:
        if self.error is None:
            try:
                self.stream.flush()
            except OSError as exc:
                self._fail(exc)

    def __getattr__(self, name):
        return getattr(self.stream, name)

    def finish(self, status: int) -> int:
        self.flush()
        if self.error is None:
            return status
        reason = self.error.strerror or str(self.error)
        print(f"cosim: standard output failed ({reason}); the printed summary is lost, the "
              "results were written", file=sys.stderr)
        return status or 1


def main(argv: list[str] | None = None) -> int:
    stdout = _GuardedStdout(sys.stdout)
    sys.stdout = stdout
    try:
        status = _main(argv)
    except KeyboardInterrupt:  # before a command starts (reading the arguments)
        print("cosim: interrupted", file=sys.stderr)
        status = 130
    finally:
        sys.stdout = stdout.stream
    return stdout.finish(status)


def _refuse_shipped_models_output(args) -> None:
    """An ``--out`` or ``--json`` in the shipped ``models/`` folder (or under it) is refused:
    what every run reads by default changes only with ``--update-shipped``, which names that
    folder itself (a source checkout only).  The writers refuse the same
    (:func:`cosim.files.shipped_models_problem`); this names the option, before any work."""
    from cosim.files import shipped_models_problem

    if getattr(args, "update_shipped", False):
        return  # the command's own checks: --update-shipped beside --out or --json is refused
    for option in ("out", "json"):
        value = getattr(args, option, None)
        problem = None if value is None else shipped_models_problem(value)
        if problem is not None:
            raise UserError(f"--{option} {value}: {problem}; choose another --{option}")


def _output_folder(args) -> Path | None:
    """The folder a command may create for its output (``--out``, or where ``cosim train`` and
    ``cosim export onnx`` write by default): removed again when the command fails and leaves it
    empty (a sweep's default folder, known only from its file, is handled by ``_sweep``)."""
    if getattr(args, "out", None) is not None:
        return Path(args.out)
    if getattr(args, "update_shipped", None) is False and hasattr(args, "out"):
        return BUILD_MODELS_DIR  # (cosim design's --update-shipped has no default folder)
    return None


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # the command's own usage, not the top level's (unless given before it)
        words = list(sys.argv[1:] if argv is None else argv)
        command_at = words.index(args.command) if args.command in words else len(words)
        before_command = any(word in words[:command_at] for word in unknown)
        command_parser = (parser if before_command else
                          getattr(args, "_parser", getattr(args, "_group_parser", parser)))
        command_parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    if not hasattr(args, "_run"):
        group_parser = getattr(args, "_group_parser", None)
        if group_parser is None:
            parser.print_help(sys.stderr)
            return 2
        group_parser.print_help(sys.stderr)
        words = [c.words[1] for c in COMMANDS if c.words[0] == args.command and len(c.words) > 1]
        print(f"cosim: error: cosim {args.command}: expected one of {', '.join(words)}",
              file=sys.stderr)
        return 2
    from contextlib import nullcontext

    from cosim.files import removed_if_left_empty

    if getattr(args, "out", None) == "":
        print(f"cosim: error: cosim {args.command}: --out is empty; expected a folder",
              file=sys.stderr)
        return 2
    try:
        _refuse_shipped_models_output(args)
    except UserError as exc:
        print(f"cosim: error: {exc}", file=sys.stderr)
        return exc.exit_code
    folder = _output_folder(args)
    # SIGTERM is handled like Ctrl-C by every command: stop, remove temporary output, keep old
    # results (without it the process died where it stood, leaving hidden partial files)
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if main_thread else None
    try:
        with removed_if_left_empty(folder) if folder is not None else nullcontext():
            return int(args._run(args) or 0)
    except UserError as exc:
        print(f"cosim: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("cosim: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:  # the machine refused (disk full, read-only, ...): no traceback
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"cosim: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
