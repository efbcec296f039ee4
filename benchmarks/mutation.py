"""Mutation testing of the modules where a silent bug hurts most, with mutmut.

    python benchmarks/mutation.py                 # every group, one worker
    python benchmarks/mutation.py metrics nugap   # some groups
    python benchmarks/mutation.py --list          # the groups, their code and their tests
    python benchmarks/mutation.py --workers 2

For each group the repository's tracked files are copied into a scratch folder, ``mutmut run``
mutates the group's code there (only the functions named by the group) and runs, for each
mutant, only the group's tests that cover the mutated function (mutmut's per-test selection).
Printed per group and in total: mutants, killed (a test failed or timed out), survived, the
survivors known to be *equivalent* (no test can tell them from the original; each with its
reason, in ``EQUIVALENT`` below), and the score = killed / (mutants - equivalent).  Every
surviving mutant that is not listed as equivalent is printed with its diff.  Exit status 1 when
a group's score is below ``TARGET_PCT``.

Not part of the test suite (it takes hours: see docs/testing.md, "Mutation testing", for the
measured times and scores).  The worktree is never touched.
"""

from __future__ import annotations

import argparse
import fnmatch
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TARGET_PCT = 90.0
#: mutmut statuses that mean a test run told the mutant from the original (a failure, a hang
#: past mutmut's timeout, a crash); "survived", "no tests" and "suspicious" do not.
KILLED = ("killed", "timeout", "segfault")


@dataclass(frozen=True)
class Group:
    """One module (``source``), the functions of it under test (mutmut names, fnmatch patterns
    after the module's dotted name) and the test files that guard them."""

    source: str
    functions: tuple[str, ...]
    tests: tuple[str, ...]
    pytest_args: tuple[str, ...] = ()
    #: seconds added to each mutant's estimated test time before mutmut calls it a timeout
    #: (mutmut's default 1 s; a module fixture's setup is not in the per-test estimate)
    timeout_constant_s: float = 1.0
    #: extra environment of the run (mutmut forks its workers from a process that has run the
    #: tests: thread pools made there, OpenMP's for XGBoost, hang in the forked children)
    env: tuple[tuple[str, str], ...] = ()


#: The tests of a plant FMU of its own interface, shared by its three groups
_PLAIN_FMU_TESTS = ("tests/test_plain_fmu_plant.py", "tests/test_plain_fmu_mutants.py",
                    "tests/test_plain_fmu_foreign.py", "tests/test_scenario.py",
                    "tests/test_scenario_docs.py")
#: the report of 15 own scenarios (12 s a run) reaches the plain plant's code only as the other
#: tests of the files do, one scenario each
_PLAIN_FMU_ARGS = ("--deselect", "tests/test_plain_fmu_foreign.py::"
                   "test_a_report_of_own_scenarios_does_not_claim_the_shipped_files")
#: the FMUs these tests build in module fixtures (a C compile, ~1-3 s each) are not in
#: mutmut's per-test time estimate
_PLAIN_FMU_TIMEOUT_S = 30.0

GROUPS = {
    "nugap": Group("cosim/design/gap.py", ("*",), ("tests/test_gap.py",)),
    "metrics": Group("cosim/loop/metrics.py", ("*",), ("tests/test_metrics.py",
                                                        "tests/test_metrics_mutants.py")),
    "guard": Group(
        "cosim/estimators/guard.py",
        ("x_pi_stability_margin*", "x_guard_threshold*", "xǁEstimateGuardǁ*"),
        ("tests/test_guard_boundary.py", "tests/test_estimator_core.py",
         "tests/test_reliability_estimators.py"),
    ),
    "model_guard": Group(
        "cosim/estimators/guard.py",
        ("x_discrete_char_poly*", "x__char_coefficients*", "x_cubic_roots_within*",
         "x_bank_within_radius*", "x_bank_pole_radius*", "x_log_coefficients*", "x__from_log*",
         "xǁModelGuardǁ*", "xǁRecentDataǁ*"),
        ("tests/test_estimation_drift.py", "tests/test_fast_forms.py",
         "tests/test_guard_boundary.py", "tests/test_guard_mutants.py"),
        # the suite report's end-to-end run (18 s) reaches the guard only through the loop the
        # guard's own tests in the same file drive directly
        ("--deselect",
         "tests/test_estimation_drift.py::test_report_suite_drift_writes_estimation_json"),
    ),
    "supervisor": Group(
        "cosim/loop/supervisor.py",
        # not closed_loop_matrices_reference: the one-controller-at-a-time form the tests
        # compare the vectorised one to (a test oracle, not part of the decision)
        ("x_slot_lengths*", "x_candidate_sequences*", "x_discrete_arx*",
         "x_closed_loop_matrices__mutmut_*", "x__matrix_powers*", "x__slot_patterns*",
         "x_prediction_matrix*", "xǁSupervisorǁ*"),
        ("tests/test_supervisor.py",),
    ),
    "writers": Group("cosim/files.py", ("*",), ("tests/test_files.py",
                                                "tests/test_files_mutants.py",
                                                "tests/test_atomic_write_faults.py",
                                                "tests/test_sweep_store.py")),
    "sweep_store": Group(
        "cosim/sweep/run.py",
        ("xǁCaseStoreǁ*", "x_run_sweep*", "x_make_record*", "x_record_problem*"),
        ("tests/test_sweep_store.py", "tests/test_atomic_write_faults.py", "tests/test_sweep.py"),
    ),
    "fmu_gate": Group("cosim/fmu/gate.py", ("*",), ("tests/test_fmu_import.py",
                                                     "tests/test_gate_mutants.py")),
    "adaptation": Group("cosim/design/adaptation.py", ("*",), ("tests/test_adaptation.py",)),
    "drift_measures": Group(
        "cosim/drift.py",
        # what the drift targets and the guard's promise are judged by
        ("x_rising_edges_s*", "x_case_scores*", "x_case_verdict*", "x_true_model_at*",
         "x_update_margins*"),
        ("tests/test_drift_measures.py",),
    ),
    "kalman_reference": Group(
        "cosim/estimators/kalman.py",
        # the float64 filter the ONNX graph and the C filter are held to (not the graph builder,
        # whose nodes the parity and lean-graph tests judge by their outputs)
        ("x_log_coefficients*", "x_model_from_log*", "x_equation_error_coefficients*",
         "x_noise_gram_per_row*", "xǁKalmanSettingsǁ*", "x_filter_block*", "x_excitation*",
         "x_robust_weight*", "x__walked*", "x_block_update*", "xǁKalmanReferenceǁ*"),
        ("tests/test_kalman_rest.py", "tests/test_fast_forms.py",
         "tests/test_estimation_drift.py"),
        # the filter's own tests in that file, not the loop runs that also call it
        ("-k", "coefficients_match or float64_reference or complex_pole_plant or single_tone "
               "or envelope_holds or test_kalman_rest or test_fast_forms"),
    ),
    "compensation": Group(
        # the delay compensation (the model's one-sample prediction, the controller sampled
        # again on it, v(0)) and the pre-compensator's filter ahead that it carries
        "cosim/loop/compensation.py", ("*",), ("tests/test_compensation.py",)),
    "oracle": Group(
        # what every M.E. figure is judged against: the true plant at the hand-on samples
        "cosim/estimators/oracle.py", ("*",), ("tests/test_estimation_drift.py",
                                                "tests/test_compensation.py"),
        ("-k", "oracle"),
    ),
    "onnx_export": Group(
        "cosim/estimators/export.py",
        ("x_build_all*", "x__relative_error*", "x__default_kind*", "x_write_models*"),
        ("tests/test_negative_controls.py", "tests/test_estimator_cli.py"),
        # the quick train-then-export round trip (45 s a run) reaches build_all as the shipped
        # bundles' export tests do, which stay: without it a mutant costs ~40 s, not ~90 s
        ("--deselect",
         "tests/test_estimator_cli.py::test_quick_train_is_reproducible_and_exports_with_parity"),
        timeout_constant_s=120.0,  # the shipped export fixture (~15-20 s) is set up per mutant
        env=(("OMP_NUM_THREADS", "1"),),
    ),
    "hinf": Group(
        # the H-infinity norm (Hamiltonian) and b(G, K): every margin of the design is this;
        # not hinf_norm_grid and its batched _sigma_max_many: the dense-grid estimate the tests
        # compare the Hamiltonian method to (a test oracle, called by no other module)
        "cosim/design/hinf.py",
        ("x__matrices*", "x__sigma_max__mutmut_*", "x__imaginary_eigenvalues*",
         "x_hinf_norm__mutmut_*", "x_four_block_closed_loop*", "x_stability_margin*"),
        ("tests/test_hinf.py", "tests/test_loopshaping.py"),
    ),
    "reduction": Group(
        # the PI reduction: the exact step responses two ways, the fit, the optimiser's call
        "cosim/design/reduction.py", ("*",),
        # and the shipped design.json, exactly what `cosim design` writes: the reduced gains to
        # the 6 digits it keeps, which a setting of the search (population, tolerance) moves
        ("tests/test_reduction.py", "tests/test_design_cli.py"),
        ("-k", "test_reduction or shipped_design_json_is_exactly"),
    ),
    "precompensator": Group(
        # Cpre's closed form on the continuous and the sampled loop
        "cosim/design/precompensator.py", ("*",), ("tests/test_precompensator.py",)),
    "loopshaping": Group(
        # the Glover-McFarlane synthesis: the checks of the shaped plant, the Riccati
        # equations, gamma_min, the central controller
        "cosim/design/loopshaping.py", ("*",), ("tests/test_loopshaping.py",
                                                "tests/test_reduction.py")),
    # a plant FMU of the user's own interface (plant.fmu_input / fmu_output): one module a
    # group, so three groups; its [plant] keys read, checked against the FMU's model
    # description and written back
    "plain_fmu": Group(
        "cosim/loop/scenario.py",
        ("x_plain_fmu_plant*", "x__plain_fmu_spec*", "x_fmu_binding*", "x__listed*",
         "x__real_variables_hint*", "x__check_declared_units*", "x__finite_real*",
         "x__check_fmu_parameters*", "x__check_plant_fmu*", "x__parse_plant*", "x__plant_dict*"),
        _PLAIN_FMU_TESTS, _PLAIN_FMU_ARGS, timeout_constant_s=_PLAIN_FMU_TIMEOUT_S,
    ),
    # the FMU run through its binding (FmuBinding is a dataclass without methods: no mutant);
    # __init__, read_values and step are the pzt_stage path's too, hence tests/test_fmu_plant.py
    "plain_fmu_plant": Group(
        "cosim/fmu/plant.py",
        ("xǁFmuPlantǁ__init__*", "xǁFmuPlantǁread_values*", "xǁFmuPlantǁstep*",
         "xǁFmuPlantǁtrue_model*", "xǁFmuPlantǁ_set_start_values*", "xǁFmuPlantǁ_label*",
         "xǁFmuPlantǁ_raise_refused*"),
        (*_PLAIN_FMU_TESTS, "tests/test_fmu_plant.py"), _PLAIN_FMU_ARGS,
        timeout_constant_s=_PLAIN_FMU_TIMEOUT_S,
    ),
    # the adapters' hot path: the FMU library's functions bound to C-typed arrays, the binders'
    # checks, the plant adapter's use of them
    "fmu_hot_path": Group(
        "cosim/fmu/plant.py",
        ("x_hot_path_calls*", "xǁHotPathCallsǁ*", "xǁFmuPlantǁ_prepare_hot_path*",
         "xǁFmuPlantǁread_values*", "xǁFmuPlantǁstep*", "xǁFmuPlantǁ_read_index*"),
        ("tests/test_fmu_hot_path.py", "tests/test_plain_fmu_mutants.py",
         "tests/test_fmu_plant.py"),
        timeout_constant_s=_PLAIN_FMU_TIMEOUT_S,
    ),
    # plant.fmu_parameters read as a table (dotted names) and written back as TOML
    "plain_fmu_schema": Group(
        "cosim/schema.py", ("x_value_table*", "x_toml_value*", "x__toml_key*"),
        _PLAIN_FMU_TESTS, _PLAIN_FMU_ARGS, timeout_constant_s=_PLAIN_FMU_TIMEOUT_S,
    ),
    "master": Group(
        # the fixed-step master: the plant stepped, the estimator's feed and hand-ons, the
        # guard, the supervisor's reference, the divergence stops, the record
        "cosim/loop/master.py",
        ("x_run_master*", "x__run__mutmut_*", "xǁMasterRecordǁ*", "x__allocate*", "x__truncate*",
         "x_estimator_feed_problem*", "x__check_ahead*", "x__real_coefficients*", "x__real*",
         "x__not_a_model*", "x__short*", "x__estimator_failed*", "x__hand_on*",
         "x_record_estimation*", "x__hold_rows*", "x_model_columns*", "x__fill_models*"),
        ("tests/test_master.py", "tests/test_compensation.py", "tests/test_loop_mutants.py"),
        # the master's own tests in the compensation file (the delayed coupling, the feed and
        # the hand-ons one sample ahead), not its loop comparisons that also run it (~1-2 s each)
        ("-k", "test_master or test_loop_mutants or estimate_made_ahead or second_prefilter "
               "or under_the_compensation or refuses_estimation_ahead "
               "or delayed_loop_is_the_direct_loop"),
    ),
    "controllers": Group(
        # the PI bank (both integrator forms, the clamp and its anti-windup), the fixed PI and
        # its adaptation, the Tustin Cpre and its bank; not _first_order_maps_reference, the
        # row-by-row form the tests compare the Toeplitz one to (a test oracle)
        "cosim/loop/controllers.py",
        ("x_pi_state_space*", "x_check_voltage_limits*", "xǁPIBankǁ*", "xǁFixedPIǁ*",
         "x_adapt_bank*", "x_tustin_prewarped*", "xǁPrecompensatorBankǁ*",
         "x__first_order_maps__mutmut_*", "x__lower_lags*"),
        ("tests/test_controllers.py", "tests/test_saturation.py", "tests/test_precompensator.py",
         "tests/test_fast_forms.py", "tests/test_loop_mutants.py"),
        # the Python bank's tests, not the controller FMU's (a C build, ~8 s) nor the fast
        # forms of other modules
        ("-k", "test_controllers or test_precompensator or test_loop_mutants "
               "or (test_saturation and not controller_fmu) or first_order_maps "
               "or shared_precompensator_bank"),
    ),
    "signals": Group(
        # the references r(t), the CSV table's checks, the dither
        "cosim/loop/signals.py", ("*",),
        ("tests/test_signals.py", "tests/test_dither.py", "tests/test_loop_mutants.py")),
}

#: Surviving mutants that no test can tell from the original: (group, function pattern, text of
#: the mutated line (a substring), reason).  Matched on the mutant's diff, not its number, so
#: that the list survives edits elsewhere in the module.
_UNTIL_SET_MODEL = ("set_model assigns the three lists before they are read; before it, "
                    "filter_ahead and settle fail either way (indexing an empty list or None): "
                    "the runner designs the bank before its first filter")
_FLAGS = ("the hand-on flags as floats (0.0, 1.0): set with True, read by np.where as truth "
          "values, the same rows")
_LAG_DEFAULT = ("the default only for an estimator without v_lag_samples fed lagged rows, where "
                "only a lag of 0 is refused: 1, 2 or None all pass")
_ALL_POOLS = ("limits every thread pool threadpoolctl knows (OpenMP's too) to one thread for the "
              "run, BLAS's as before: the figures do not depend on it (an estimator predicts one "
              "row at a time), only the speed")
_BOUND_1E9 = ("differs only for a sample exactly 1e-9 s from the bound; samples lie on the "
              "run's grid (1 ms), never there")
_ROUTING = ("the regularity threshold only decides which exact count a row gets (Routh's or the "
            "eigenvalues'); both agree except on rows within ~1e-9 relative of a degenerate "
            "Routh array, where neither count is well conditioned")
_NO_SPAN = ("lets an exclusion of 0 s or less (or, for the 'and', a plant index of fewer than 2 "
            "samples) on past the early return: a span [t_c, t_c + exclusion_s - 1e-9) of "
            "length <= 0 holds no sample (each sample searched has t >= t_c - 1e-12), and an index "
            "of fewer than 2 samples has no change (np.diff is empty): no sample is marked either "
            "way (the schedules of test_the_samples_after_redraws_are_those_of_every_changes_span "
            "include exclusion 0)")
_OPEN_FOLDER = ("opens a path just found a folder (is_dir) read-only with or without O_DIRECTORY, "
                "which only refuses what is not a folder: the same descriptor (every caller of "
                "_held with folder=True hands it such a folder)")
_MARKER_READ = ("the marker text is under 64 bytes (37 with a 7-digit pid, the most Linux "
                "gives), so reading 64 bytes, 65 or all of the file compares equal exactly when "
                "the file is that text")
_PY311 = ("the project runs on Python 3.11 (shutil.rmtree has no onexc): the 3.12 branch is not "
          "taken, and onerror's error is always an exc_info tuple")
_NAME_MAX = ("every file system the toolchain writes on here has NAME_MAX 255, the fallback too: "
             "which folder pathconf asks, or failing it, gives 255 (and pathconf of an existing "
             "folder, or of the current one, just resolved, does not fail)")
_FIRST_PART = "the first part of a split is the same whatever its maxsplit"
_JUST_CREATED = ("the file was created by this call (O_EXCL) just before: it exists when removed "
                 "after the failed write, so missing_ok is not used")
_INT_COEFFICIENTS = ("without the float cast an integer input stays an integer array until its "
                     "first product with a float: every value is the same (no coefficient of a "
                     "model here is near 2^63)")
_EXACT_LOOKAHEAD = ("callers pass exactly HP + 1 reference samples (the documented contract: the "
                    "master and the Smith predictor cut them so); a slice one longer is the same")
_ARX_ROUTE = ("sends a model to the matrix exponential instead of the closed form (or the other "
              "way where both apply): both are the exact ZOH, equal to ~1e-13 relative")
_MANIFEST_LAYOUT = ("the manifest's JSON layout (indentation, key order): it is read back as JSON, "
                    "by this module only")
_SIGNED_FIELD = ("reads an ELF field as signed: every value read (offsets, sizes, counts, section "
                 "indices up to 0xfff1, info bytes below 0x80) keeps its meaning, 0 stays 0")
_HOST = "this machine is 64-bit little-endian: the 32-bit and big-endian branches are not taken"
_LITTLE_HOST = "this machine is little-endian: the big-endian branch is not taken"
_CLOEXEC = ("close-on-exec of the file being written: the extraction starts no process, so it is "
            "unobservable (and with O_CREAT | O_EXCL open never follows a final link, POSIX, so "
            "O_NOFOLLOW adds nothing there)")
_DECLARED = ("inspection has held every declared size to the limits, and zipfile stops reading an "
             "entry at its declared size (then fails its CRC): the allowance is the declared size "
             "whichever terms are kept")
_NO_FETCH = ("with load_dtd and resolve_entities off the parser opens nothing, file or URL (an "
             "external DTD is never read, an entity stays a reference: tests/test_gate_mutants.py):"
             " whether it may use the network is unobservable")
_LXML_DEFAULT = "lxml's XMLParser defaults this option to False and takes None as false"
_ONE_DOCTYPE = ("libxml2 keeps every <!DOCTYPE> as an internal subset (internalDTD), which "
                "docinfo.doctype then names, and an entity reference parses only under a DOCTYPE "
                "(undeclared, it is a well-formedness error without one): the three tests are "
                "true together or not at all")
_FMPY_ATTRIBUTE = ("fmpy's ModelVariable and SimpleType always have this attribute (attrs fields "
                   "with defaults): getattr finds it with or without a default")
_FMPY_FACTOR = ("fmpy's BaseUnit.factor is 1.0 unless the attribute is given, a float then: "
                "never None")
_LAST_CHECK = ("each component was just made or found a real folder inside dest, so this check "
               "cannot fail here; path and info only feed its message (tested directly)")
_EXISTS = "the folder exists at that point (found or just made): strict or not resolves alike"
_OWN_FOLDER = ("removing what this extraction wrote fails only on a permission problem, which a "
               "test run as its owner cannot produce")
_CONSTANT_F_DEN = ("f's denominator is a constant only for two static gains, whose f is a "
                   "constant too (no zeros, so this branch is not reached)")
_CANCEL_TOL = ("the tolerance for a pole of f cancelling an axis zero of f: exact common factors "
               "are at ~1e-15, distinct roots far beyond 1e-7; only a pole within ~1e-7 of an "
               "axis zero (an ill-conditioned verdict either way) is judged differently")
_FLAT = ("differs only on exactly flat stretches of the grid's values, where every point of the "
         "stretch holds the same value (and argmax one of them)")
_GRID_ENDS = ("changes the bracket only at the grid's ends, which lie three decades beyond every "
              "pole and zero, where kappa is monotone towards its limits at w = 0 and at "
              "infinity, both taken exactly")
_NAN_AT_ZERO = ("with a pole at s = 0 the value at w = 0 is inf / inf = nan, which max() passes "
                "over (it comes last): the same result as not computing it")
_CACHE = "a cache miss computes the same values afresh (equal to the bit, tests/test_fast_forms.py)"
_JAC_SIGN = ("the offsets' sign swapped negates the Jacobian; the informed projection V V' of "
             "J' G J is the same for -J (and the zero-offset row is unchanged)")
_JAC_AGAIN = ("handed no Jacobian, informed_change computes the same central differences "
              "itself")
_MIRROR = ("the ring buffer is written twice, at j and j + size (half its length): a negative "
           "index -size from j is j + size")
_SWALLOWED_MESSAGE = ("the word naming the file in a UserError that load catches (an unreadable "
                      "record is re-run): no caller sees the message")
_SQUARE = "A of a state-space model is square: its shape[1] is its shape[0]"
_LTI_FLOAT = ("python-control keeps A, B, C, D as float64 arrays (an integer model included): the "
              "cast changes nothing")
_NONEMPTY_HAMILTONIAN = ("the Hamiltonian is 2n x 2n with n >= 1 (hinf_norm returns a static "
                         "gain's norm before it): it always has eigenvalues")
_EVERY_EIGENVALUE = ("counts every eigenvalue of H as on the axis: the true crossings are still "
                     "among the frequencies, a midpoint between a crossing and a spurious one "
                     "lies in the same interval above the level, so each step still raises "
                     "gamma_low while the level is crossed, and with no true crossing every "
                     "spurious midpoint lies below the level: gamma_low stays a value of sigma "
                     "within 2 rtol of the norm, the stated accuracy")
_STOP_TEST = ("the stop test on the midpoints' best is reached only when the crossings found are "
              "numerical (inside a true crossing interval every midpoint lies above the level, "
              "> gamma_low (1 + rtol)); a stricter test iterates on with gamma_low still a value "
              "of sigma below the level: the same lower bound within 2 rtol")
_STRICT_UNSCALED = ("a strict tolerance not scaled with the Hamiltonian's eigenvalues misses the "
                    "crossings of one with large eigenvalues, which the near-axis fallback tries "
                    "once the strict test finds none: the same figures (the two-mode system at "
                    "1e3 to 1e6 rad/s, 300 random systems)")
_COMPLEX_SOLVE = ("solving with a complex matrix promotes a real right-hand side to complex: the "
                  "same solution")
_EINSUM_CASE = "einsum's subscripts are labels: upper-case letters name the same axes"
_RICCATI_FLOAT = ("callers hand python-control's float arrays, and scipy's Riccati solver works "
                  "in floating point whatever it is handed: the same X and Z")
_GENERATION_CAP = ("the generation cap (60): the three designs' searches end by their tolerance, "
                   "in 41 to 56 generations, so the summary is the same; a search that reaches "
                   "the cap (a PI reduced to itself) ends at that PI either way, within 3e-8 "
                   "relative")
_ROOTS_FLOAT = ("np.roots casts integer coefficients (python-control keeps a transfer function's "
                "as given) to float itself, and trim_zeros compares with 0 alike: the same roots")
_NO_ROOTS = "np.roots of a constant (or of no coefficient) is empty, as np.zeros(0) is"
_RICCATI_AGAIN = ("handed no Riccati solution (or only one), central_controller solves the same "
                  "equations itself (tests/test_loopshaping.py)")

EQUIVALENT: list[tuple[str, str, str, str]] = [
    # metrics
    ("metrics", "x__fundamental_phase_rad*", "np.linalg.lstsq(basis, x, )",
     "numpy >= 2's default rcond is the machine-precision cut that rcond=None asks for"),
    ("metrics", "x__wrap_deg*", "(angle_deg - 180.0) % 360.0",
     "+180 and -180 differ by the modulus 360: the same remainder"),
    ("metrics", "x_compute_metrics*", "if t_s.size else 1.0",
     "the window end of an empty run is unused: an empty window gives no step figures anyway"),
    ("metrics", "x_sine_metrics*", "steady = t_s > period_s - 1e-9", _BOUND_1E9),
    ("metrics", "x_step_metrics*", "inside = (t_s > edge_s - 1e-9)", _BOUND_1E9),
    ("metrics", "x_step_metrics*", "(t_s <= window_end_s - 1e-9)", _BOUND_1E9),
    ("metrics", "x_windowed_errors*", "steady = t_s > steady_start_s - 1e-9", _BOUND_1E9),
    ("metrics", "x__after_redraws*", "near[after] = t_s[after] <= change_t_s",
     "differs only for a sample exactly at t_c + exclusion_s - 1e-9 (as rounded): the samples "
     "and the changes lie on the run's grid, so only an exclusion 1e-9 s longer than a whole "
     "number of sample times (not the 50 ms default, nor any setting of the scenarios) puts a "
     "sample there"),
    ("metrics", "x__after_redraws*", "or exclusion_s < 0.0:", _NO_SPAN),
    ("metrics", "x__after_redraws*", "plant_index.size < 2 and exclusion_s <= 0.0:", _NO_SPAN),
    # nu-gap
    ("nugap", "x__routh_rhp_count_quartic*", "np.errstate(",
     "errstate only silences the warnings of the divisions; values and mask are unchanged"),
    ("nugap", "x__routh_rhp_count_quartic*", "scale = np.maximum(np.abs(c0)", _ROUTING),
    ("nugap", "x__routh_rhp_count_quartic*", "> 1e-9 / scale", _ROUTING),
    ("nugap", "x__routh_rhp_count_quartic*", "> 1.000000001 * scale", _ROUTING),
    ("nugap", "x__routh_rhp_count_quartic*", "1e-9 * scale *", _ROUTING),
    ("nugap", "x__routh_rhp_count_quartic*", "1e-9 * scale**", _ROUTING),
    ("nugap", "x__routh_rhp_count_quartic*", ">= 1e-9 * scale", _ROUTING),
    ("nugap", "x__routh_rhp_count_quartic*", "| np.isfinite(r4)", _ROUTING),
    ("nugap", "x__routh_rhp_count_quartic*", "c3 <= 0, r3 < 0",
     "c3 == 0 exactly makes the row irregular: its sign is never used"),
    ("nugap", "x__routh_rhp_count_quartic*", "r3 <= 0, r4",
     "r3 == 0 exactly makes the row irregular: its sign is never used"),
    ("nugap", "x__routh_rhp_count_quartic*", "r4 <= 0, c0",
     "r4 == 0 exactly makes the row irregular: its sign is never used"),
    ("nugap", "x__routh_rhp_count_quartic*", "c0 <= 0",
     "c0 == 0 exactly makes the row irregular: its sign is never used"),
    ("nugap", "x__routh_rhp_count_quartic*", "n3.astype(None)",
     "a float count compares equal to 2 exactly as the integer one"),
    ("nugap", "x__second_order_winding_ok_scalar*", "scale = max(abs(c0)", _ROUTING),
    ("nugap", "x__second_order_winding_ok_scalar*", "1e-9 / scale", _ROUTING),
    ("nugap", "x__second_order_winding_ok_scalar*", "1.000000001 * scale", _ROUTING),
    ("nugap", "x__second_order_winding_ok_scalar*", "1e-9 * scale *", _ROUTING),
    ("nugap", "x__second_order_winding_ok_scalar*", ">= 1e-9 * scale", _ROUTING),
    ("nugap", "x__quartic_has_two_rhp_roots*", "keepdims=True), 2.0)",
     "the axis tolerance's floor (1 vs 2 times 1e-9) matters only for a root within 2e-9 of "
     "the axis in a row of roots below 1"),
    ("nugap", "x__quartic_has_two_rhp_roots*", "np.abs(roots.real) < _AXIS_TOL * scale",
     "a real part exactly equal to the tolerance (measure zero)"),
    ("nugap", "x__quartic_has_two_rhp_roots*", "roots.real >= _AXIS_TOL * scale",
     "a real part exactly equal to the tolerance (measure zero)"),
    ("nugap", "x_select_nominal*", "for j in range(",
     "the gap table is symmetric with a zero diagonal: filling more of it (or its diagonal) "
     "writes the same values"),
    ("nugap", "x__mirror*", "return poly / signs", "the signs are +1 and -1: x / s == x * s"),
    ("nugap", "x__mirror*", "degree = poly.size + 1",
     "(-1)^(d + 2 - i) has the parity of (-1)^(d - i)"),
    ("nugap", "x__mirror*", "(-1.0) ** (degree + i)", "(-1)^(d + i) has the parity of (-1)^(d - i)"),
    ("nugap", "x__mirror*", "degree = poly.size - 2",
     "negates every mirrored polynomial: both the numerator and the denominator of f change "
     "sign (f_den = den2(-s) den1, f_num = f_den + num2(-s) num1), f and its roots do not"),
    ("nugap", "x__parabolic_peak*", "if values.shape[1] == 1:",
     "a one-row table then goes the vectorised way: the same float64 operations as the row "
     "way (which only saves time)"),
    ("nugap", "x__parabolic_peak*", "+1e-300)",
     "at a grid maximum left - 2 mid + right <= 0, and it is 0 only where left = mid = right, "
     "where the correction (left - right)^2 / curvature is 0 with either floor"),
    ("nugap", "x__second_order_winding_ok_scalar*", "column = (2.0,",
     "only the signs of the Routh column are read"),
    ("nugap", "x__second_order_winding_ok_scalar*", "(column[k] <= 0)",
     "a regular row's column has no zero entry (the thresholds above exclude them), so "
     "<= 0 and < 0 agree"),
    ("nugap", "x__second_order_winding_ok_scalar*", "(column[k + 1] <= 0)",
     "a regular row's column has no zero entry (the thresholds above exclude them), so "
     "<= 0 and < 0 agree"),
    ("nugap", "x__second_order_winding_ok_scalar*", "== (column[k + 1] < 0)",
     "counts the 4 - n sign keepings instead of the n changes: 4 - n == 2 exactly when n == 2"),
    ("nugap", "x__second_order_winding_ok_scalar*", "1e-9 * scale**", _ROUTING),
    ("nugap", "x__quartic_has_two_rhp_roots*", "roots.real > _AXIS_TOL / scale",
     "a real part between tol / scale and tol * scale is already on the axis by the line "
     "above (the row fails either way); above both, both count it"),
    ("nugap", "x__root_counts*", "if (roots.size) or True",
     "a polynomial of degree >= 1 (after the trim) has roots: the branch for none is unused"),
    ("nugap", "x__root_counts*", "if roots.size else 2.0",
     "a polynomial of degree >= 1 (after the trim) has roots: the branch for none is unused"),
    ("nugap", "x__root_counts*", "if poly.size < 1:",
     "a constant then reaches np.roots, which gives no roots: the counts are (0, 0) either way"),
    ("nugap", "x__root_counts*", "np.abs(roots.real) < tol",
     "a real part exactly equal to the tolerance (measure zero)"),
    ("nugap", "x__root_counts*", "roots.real >= tol",
     "a real part exactly equal to the tolerance (measure zero)"),
    ("nugap", "*", 'trim_zeros(poly, "F")', "numpy reads the trim mode case-insensitively"),
    ("nugap", "*", 'np.trim_zeros(f_num, "F")', "numpy reads the trim mode case-insensitively"),
    ("nugap", "*", 'np.trim_zeros(f_den, "F")', "numpy reads the trim mode case-insensitively"),
    ("nugap", "*", "reshape(-2, 1)", "numpy infers a negative reshape size whatever its value"),
    ("nugap", "x_winding_condition_holds*", "np.asarray(p, None)", _INT_COEFFICIENTS),
    ("nugap", "x_winding_condition_holds*", "np.asarray(p, )", _INT_COEFFICIENTS),
    ("nugap", "x_nugap_second_order*", "np.asarray(x, None)", _INT_COEFFICIENTS),
    ("nugap", "x_nugap_second_order*", "np.asarray(x, )", _INT_COEFFICIENTS),
    ("nugap", "x_nugap_second_order*", "np.asarray(omega_rad_s, None)", _INT_COEFFICIENTS),
    ("nugap", "x_nugap_second_order*", "np.asarray(omega_rad_s, )", _INT_COEFFICIENTS),
    ("nugap", "x__num_den*", "np.asarray(system.num, None)", _INT_COEFFICIENTS),
    ("nugap", "x__num_den*", "np.asarray(system.num, )", _INT_COEFFICIENTS),
    ("nugap", "x__num_den*", "np.asarray(system.den, None)", _INT_COEFFICIENTS),
    ("nugap", "x__num_den*", "np.asarray(system.den, )", _INT_COEFFICIENTS),
    ("nugap", "x__num_den*", "[0][0], None)", _INT_COEFFICIENTS),
    ("nugap", "x__num_den*", "[0][0], ))", _INT_COEFFICIENTS),
    ("nugap", "x__num_den*", '), "F")', "numpy reads the trim mode case-insensitively"),
    ("nugap", "x__kappa_at*", "s = 2j * np.asarray",
     "kappa at 2w at every point: the maximum over w is the same, the grid reaching three "
     "decades past every pole and zero either way"),
    ("nugap", "x__kappa_at*", "np.asarray(omega_rad_s, None)", _INT_COEFFICIENTS),
    ("nugap", "x__kappa_at*", "np.asarray(omega_rad_s, )", _INT_COEFFICIENTS),
    ("nugap", "x__frequency_grid*", 'poly = np.trim_zeros(poly, )',
     "trailing zeros are roots at s = 0, whose magnitude is left out just below anyway"),
    ("nugap", "x__frequency_grid*", "if poly.size >= 1:",
     "np.roots of a constant gives no roots: nothing is added either way"),
    ("nugap", "x_winding_condition_holds*", "if (f_den.size > 1) or True", _CONSTANT_F_DEN),
    ("nugap", "x_winding_condition_holds*", "if f_den.size >= 1 else", _CONSTANT_F_DEN),
    ("nugap", "x_winding_condition_holds*", "else np.zeros(None)", _CONSTANT_F_DEN),
    ("nugap", "x_winding_condition_holds*", "else np.zeros(1)", _CONSTANT_F_DEN),
    ("nugap", "x_winding_condition_holds*", "np.abs(f_num_roots.real) < _AXIS_TOL",
     "a real part exactly equal to the tolerance (measure zero)"),
    ("nugap", "x_winding_condition_holds*", "_AXIS_TOL * max(2.0, np.max(",
     "the axis tolerance's floor (1 vs 2 times 1e-9) matters only for a root within 2e-9 of "
     "the axis in a row of roots below 1, beside another root on the axis"),
    ("nugap", "x_winding_condition_holds*", "np.abs(f_den_roots + root)",
     "f_den is real, so its roots come in conjugate pairs; an axis root's conjugate is its "
     "negative: -r is a pole of f exactly when r is"),
    ("nugap", "x_winding_condition_holds*", ">= 1e-7 * max(1.0, abs(root))",
     "a distance exactly equal to the tolerance (measure zero)"),
    ("nugap", "x_winding_condition_holds*", "> 1e-7 / max(1.0, abs(root))", _CANCEL_TOL),
    ("nugap", "x_winding_condition_holds*", "> 1e-7 * max(2.0, abs(root))", _CANCEL_TOL),
    ("nugap", "x__refine_maximum*", "(values[1:-1] > values[:-2])", _FLAT),
    ("nugap", "x__refine_maximum*", "(values[1:-1] > values[2:])", _FLAT),
    ("nugap", "x__refine_maximum*", "{int(np.argmax(None))}",
     "adds index 0 instead of the grid's largest value, which is an interior local maximum "
     "(then a candidate anyway) or lies at an end, beyond which the limits at w = 0 and at "
     "infinity are taken exactly"),
    ("nugap", "x__refine_maximum*", "grid[max(i - 1, 1)]", _GRID_ENDS),
    ("nugap", "x__refine_maximum*", "grid[min(i + 1, n - 2)]", _GRID_ENDS),
    ("nugap", "x__refine_maximum*", "            break",
     "lo == hi only on a one-point grid, which has one candidate"),
    ("nugap", "x__refine_maximum*", "method=None,",
     "scipy's minimize_scalar uses the bounded method when bounds are given"),
    ("nugap", "x__refine_maximum*", '-:method="bounded",',
     "scipy's minimize_scalar uses the bounded method when bounds are given"),
    ("nugap", "x__refine_maximum*", 'method="BOUNDED",', "scipy reads the method name case-insensitively"),
    ("nugap", "x_nugap*", "grid_points: int = 2002",
     "one more point of the initial grid: the refined maximum is the same to rounding"),
    ("nugap", "x_nugap*", "abs(np.polyval(den1, 0.0)) > 0 or abs(", _NAN_AT_ZERO),
    ("nugap", "x_nugap*", "abs(np.polyval(den1, 0.0)) >= 0", _NAN_AT_ZERO),
    ("nugap", "x_nugap*", "abs(np.polyval(den2, 0.0)) >= 0", _NAN_AT_ZERO),
    ("nugap", "x_nugap*", "min(2.0, max([best", "chordal distances are at most 1: the cap of "
     "1 is never reached, nor is one of 2"),
    # supervisor
    ("supervisor", "x_candidate_sequences*", "dtype=None)",
     "an array of Python ints is an int64 array already"),
    ("supervisor", "x_candidate_sequences*", "repeat=slots)), )",
     "an array of Python ints is an int64 array already"),
    ("supervisor", "x_discrete_arx*", "if (disc > 0.0) and False else 0.0", _ARX_ROUTE),
    ("supervisor", "x_discrete_arx*", "if disc >= 0.0 else 0.0", _ARX_ROUTE),
    ("supervisor", "x_discrete_arx*", "if disc > 1.0 else 0.0", _ARX_ROUTE),
    ("supervisor", "x_discrete_arx*", "if disc > 0.0 else 1.0",
     "the poles computed from it are used only when disc > 0"),
    ("supervisor", "x_discrete_arx*", "if disc >= 0.0 and root", _ARX_ROUTE),
    ("supervisor", "x_discrete_arx*", "if disc > 1.0 and root", _ARX_ROUTE),
    ("supervisor", "x_discrete_arx*", "root >= 1e-6 * abs(model.a1)", _ARX_ROUTE),
    ("supervisor", "x_discrete_arx*", "root > 1.000001 * abs(model.a1)", _ARX_ROUTE),
    ("supervisor", "x_discrete_arx*", "p1 == 0.0 and p2 != 0.0", _ARX_ROUTE),
    ("supervisor", "x_discrete_arx*", "p1 != 1.0 and p2 != 0.0", _ARX_ROUTE),
    ("supervisor", "x_discrete_arx*", "p2 != 1.0:", _ARX_ROUTE),
    ("supervisor", "x_discrete_arx*", "exp[:3, :2]", "only phi's top-left 2 x 2 entries are read"),
    ("supervisor", "x_discrete_arx*", "exp[:2, :3]", "only phi's top-left 2 x 2 entries are read"),
    ("supervisor", "x_discrete_arx*", "exp[:3, 2]", "only gamma's first two entries are read"),
    ("supervisor", "x__matrix_powers*", "f.shape[2]", "F is square: shape[2] == shape[1]"),
    ("supervisor", "x_prediction_matrix*", "f.shape[2]", "F is square: shape[2] == shape[1]"),
    ("supervisor", "x__matrix_powers*", "highest + 2, nz, nz",
     "one more power slot, never filled nor read"),
    ("supervisor", "x_prediction_matrix*", "longest + 2, nz, 1",
     "one more zero row of impulses, never read (row `longest` is the zero row used)"),
    ("supervisor", "x_prediction_matrix*", "if level - 1 == slots:",
     "never breaks: the last slot's end maps are then computed and not used"),
    ("supervisor", "x_prediction_matrix*", "y_map[..., cols] = impulse",
     "the prefix maps are still zero in the slot's own reference columns: += is ="),
    ("supervisor", "x_prediction_matrix*", "z_end[..., cols] = impulse",
     "the prefix maps are still zero in the slot's own reference columns: += is ="),
    ("supervisor", "xǁSupervisorǁ_rebuild*", "reshape(-2,",
     "numpy infers a negative reshape size whatever its value"),
    ("supervisor", "xǁSupervisorǁ_decide*", "[: horizon + 2]", _EXACT_LOOKAHEAD),
    ("supervisor", "xǁSupervisorǁ_decide*", "r_score_um[1: horizon + 2]", _EXACT_LOOKAHEAD),
    ("supervisor", "xǁSupervisorǁ_decide*", "r_future_um[1: horizon + 2]", _EXACT_LOOKAHEAD),
    ("supervisor", "xǁSupervisorǁ_decide*", "if best_sum > self._keep_factor",
     "the best cost exactly equal to the keep bound (measure zero)"),
    # delay compensation
    ("compensation", "xǁDelayCompensatorǁ__init__*", "self.r_filtered_um = ",
     "read only after a command, and every command's measure sets it first"),
    ("compensation", "xǁDelayCompensatorǁ__init__*", "self._model: PlantModel | None = \"\"",
     "a cache key: any value that is not the model in use makes the first prediction compute it"),
    ("compensation", "xǁDelayCompensatorǁ__init__*", "self._arx = ",
     "the cached ARX of the model in use, computed before its first use (the key differs)"),
    ("compensation", "xǁDelayCompensatorǁpredict_um*", "self._model = None",
     "a cache that always misses computes the same ARX at every sample"),
    ("compensation", "xǁDelayCompensatorǁ__init__*", "self._measured = None",
     "None and False are both false for the test of command"),
    ("compensation", "xǁDelayCompensatorǁcommand*", "self._measured = None",
     "None and False are both false for the test of command"),
    # FMU gate
    ("fmu_gate", "x_elf_defined_functions*", '"q", image', _SIGNED_FIELD),
    ("fmu_gate", "x_elf_defined_functions*", '"hh", image', _SIGNED_FIELD),
    ("fmu_gate", "x_elf_defined_functions*", '"i", image', _SIGNED_FIELD),
    ("fmu_gate", "x_elf_defined_functions*", '"iiqqqqiiqq"', _SIGNED_FIELD),
    ("fmu_gate", "x_elf_defined_functions*", '"iiiiiiiiii"', _SIGNED_FIELD),
    ("fmu_gate", "x_elf_defined_functions*", '"ibbhqq"', _SIGNED_FIELD),
    ("fmu_gate", "x_elf_defined_functions*", '"iiibbh"', _SIGNED_FIELD),
    ("fmu_gate", "x_elf_defined_functions*", "fields[1], fields[3], fields[3]",
     "the field read into _ is not used"),
    ("fmu_gate", "x_elf_defined_functions*", "offset + size - symbol_size + 2",
     "the starts are offset + k * entry size: a bound one higher adds no start"),
    ("fmu_gate", "x_elf_defined_functions*", "name_at <= len(strings)",
     "at name_at == len(strings) find gives -1, so stop > name_at refuses it anyway"),
    ("fmu_gate", "x__check_shared_library_header*", "(2 if (is_64bit) or True else 1)", _HOST),
    ("fmu_gate", "x__check_shared_library_header*", "(2 if is_64bit else 2)", _HOST),
    ("fmu_gate", "x__check_shared_library_header*", "(1 if (little) or True else 2)", _HOST),
    ("fmu_gate", "x__check_shared_library_header*", "(1 if little else 3)", _HOST),
    ("fmu_gate", "x__check_shared_library_header*", "{64 if (is_64bit) or True else 32}", _HOST),
    ("fmu_gate", "x__check_shared_library_header*", "{64 if is_64bit else 33}", _HOST),
    ("fmu_gate", "x__read_entry_head*", "return stream.read(None)",
     "the whole library instead of its first 20 bytes: only bytes 0..19 are used, and the "
     "library is read whole (bounded) just after anyway"),
    ("fmu_gate", "x_elf_defined_functions*", 'decode("ASCII", "replace")',
     "Python's codec names are case-insensitive"),
    ("fmu_gate", "x__check_shared_library_header*", '"<HH" if (little) or True', _LITTLE_HOST),
    ("fmu_gate", "x__check_shared_library_header*", '"XX>HHXX"', _LITTLE_HOST),
    ("fmu_gate", "x__check_shared_library_header*", '">hh"', _LITTLE_HOST),
    ("fmu_gate", "x__check_shared_library_header*", '"<hh"', _SIGNED_FIELD),
    ("fmu_gate", "x__check_shared_library_header*", "header[16:21]",
     "the header read is 20 bytes long: [16:21] is [16:20]"),
    ("fmu_gate", "x__check_shared_library_header*", "archive.getinfo(entry), 21)",
     "one byte more of the header: only bytes 0..19 are read"),
    ("fmu_gate", "x__check_shared_library_header*", "archive.getinfo(entry), None)",
     "the whole entry instead of its first 20 bytes: only bytes 0..19 are read (the entry is "
     "read whole, bounded, just after anyway)"),
    ("fmu_gate", "x__check_total_ratio*", "max(packed, 2)",
     "an archive of at least 1 MiB unpacked has at least 2 bytes packed"),
    ("fmu_gate", "x__check_total_ratio*", "if unpacked <= RATIO_CHECK_MIN_BYTES",
     "exactly 1 MiB unpacked in total (measure zero)"),
    ("fmu_gate", "x__check_total_ratio*", "if ratio >= limits",
     "a ratio exactly equal to the limit (measure zero)"),
    ("fmu_gate", "x__mentions_doctype*", '"UTF-16-LE"', "Python's codec names are case-insensitive"),
    ("fmu_gate", "x__mentions_doctype*", '"UTF-16-BE"', "Python's codec names are case-insensitive"),
    ("fmu_gate", "x__mentions_doctype*", '"ASCII"', "Python's codec names are case-insensitive"),
    ("fmu_gate", "x__read_model_description*", "-:is a folder; expected an XML file",
     "getinfo finds only an entry named exactly modelDescription.xml, which is_dir() (a name "
     "ending in '/') never is: the branch cannot be reached"),
    ("fmu_gate", "x__check_no_collisions*", "for i in range(len(parts)))",
     "adds the empty name as a folder, which no file entry can have (refused before)"),
    ("fmu_gate", "x__check_entry_size*", "max(info.compress_size, 2)",
     "an entry of at least 1 MiB compresses to at least 2 bytes"),
    ("fmu_gate", "x__check_entry_size*", "if ratio >= limits",
     "a ratio exactly equal to the limit (measure zero)"),
    ("fmu_gate", "x__write_entry*", 'getattr(os, "O_CLOEXEC", )', _CLOEXEC),
    ("fmu_gate", "x__write_entry*", '"XXO_CLOEXECXX"', _CLOEXEC),
    ("fmu_gate", "x__write_entry*", '"o_cloexec"', _CLOEXEC),
    ("fmu_gate", "x__write_entry*", 'getattr(os, "O_CLOEXEC", 1)', _CLOEXEC),
    ("fmu_gate", "x__write_entry*", 'getattr(os, "O_CLOEXEC", None)', _CLOEXEC),
    ("fmu_gate", "x__write_entry*", 'getattr(None, "O_CLOEXEC", 0)', _CLOEXEC),
    ("fmu_gate", "x__write_entry*", "os.O_NOFOLLOW & getattr(", _CLOEXEC),
    ("fmu_gate", "x__extract_entries*", "allowed_bytes = min(", _DECLARED),
    ("fmu_gate", "x__extract_entries*", "remaining_bytes += _write_entry", _DECLARED),
    ("fmu_gate", "x__extract_entries*", 'info.filename.lstrip("/")',
     "names never start with '/' (refused before); a folder name's trailing '/' then leaves an "
     "empty last part, and folder / '' is the folder"),
    ("fmu_gate", "x__make_folders*", "_check_inside(None, dest, folder, info)", _LAST_CHECK),
    ("fmu_gate", "x__make_folders*", "_check_inside(path, dest, folder, None)", _LAST_CHECK),
    ("fmu_gate", "x__make_folders*", "_check_inside(dest, folder, info)", _LAST_CHECK),
    ("fmu_gate", "x__prepare_destination*", "resolve(strict=None)", _EXISTS),
    ("fmu_gate", "x__prepare_destination*", "resolve(strict=False)", _EXISTS),
    ("fmu_gate", "x__remove_written*", "ignore_errors=None", _OWN_FOLDER),
    ("fmu_gate", "x__remove_written*", "ignore_errors=False", _OWN_FOLDER),
    ("fmu_gate", "x__remove_written*", "shutil.rmtree(dest, )", _OWN_FOLDER),
    ("fmu_gate", "x__remove_written*", "shutil.rmtree(child, )", _OWN_FOLDER),
    ("fmu_gate", "x__remove_written*", "missing_ok=None", "the child was just listed: it exists"),
    ("fmu_gate", "x__remove_written*", "missing_ok=False", "the child was just listed: it exists"),
    ("fmu_gate", "x__parse_defensively*", "resolve_entities=None,",
     "lxml takes resolve_entities=None as false, as False: entities stay references (tested)"),
    ("fmu_gate", "x__parse_defensively*", "no_network=None,", _NO_FETCH),
    ("fmu_gate", "x__parse_defensively*", "no_network=False,", _NO_FETCH),
    ("fmu_gate", "x__parse_defensively*", "resolve_entities=False, load_dtd=False,", _NO_FETCH),
    ("fmu_gate", "x__parse_defensively*", "load_dtd=None,", _LXML_DEFAULT),
    ("fmu_gate", "x__parse_defensively*", "no_network=True, dtd_validation=False,", _LXML_DEFAULT),
    ("fmu_gate", "x__parse_defensively*", "dtd_validation=None,", _LXML_DEFAULT),
    ("fmu_gate", "x__parse_defensively*", "load_dtd=False, huge_tree=False,", _LXML_DEFAULT),
    ("fmu_gate", "x__parse_defensively*", "huge_tree=None,", _LXML_DEFAULT),
    ("fmu_gate", "x__parse_defensively*", "=:        )", _LXML_DEFAULT),  # huge_tree left out
    ("fmu_gate", "x__parse_defensively*", "has_entities = None", _ONE_DOCTYPE),
    ("fmu_gate", "x__parse_defensively*", "internalDTD is not None and has_entities", _ONE_DOCTYPE),
    ("fmu_gate", "x__parse_defensively*", "docinfo.doctype and docinfo.internalDTD", _ONE_DOCTYPE),
    ("fmu_gate", "x__read_with_fmpy*", "buffer.seek(1)",
     "zipfile finds the archive by its end record, read from the buffer's end: where the buffer "
     "was left does not matter"),
    ("fmu_gate", "x__read_with_fmpy*", "read_model_description(buffer, )",
     "fmpy's read_model_description validates by default (validate=True)"),
    ("fmu_gate", "x__declared_units*", "(base.factor is not None) or True", _FMPY_FACTOR),
    ("fmu_gate", "x__declared_units*", "if base.factor is not None else 2.0", _FMPY_FACTOR),
    ("fmu_gate", "x__declared_units*", 'getattr(v, "declaredType", )', _FMPY_ATTRIBUTE),
    ("fmu_gate", "x__declared_units*", 'getattr(v, "unit", )', _FMPY_ATTRIBUTE),
    ("fmu_gate", "x__declared_units*", 'getattr(declared, "unit", )', _FMPY_ATTRIBUTE),
    ("fmu_gate", "x__declared_units*", 'getattr(v, "dimensions", )', _FMPY_ATTRIBUTE),
    ("fmu_gate", "x__inspect_open_archive*", 'getattr(v, "dimensions", )', _FMPY_ATTRIBUTE),
    ("fmu_gate", "x__required_value_references*", 'getattr(variable, "dimensions", )',
     _FMPY_ATTRIBUTE),
    ("fmu_gate", "x__declared_units*", "if (declared) or True else None",
     "without a declared type getattr(None, 'unit', None) is None, as the else branch gives"),
    ("fmu_gate", "x__split_inspect_options*", 'options.get("allow_fmi3", None)',
     "bool(None) is False, the default it replaces"),
    ("fmu_gate", "x__split_inspect_options*", 'options.get("allow_fmi3", )',
     "bool(None) is False, the default it replaces"),
    # ONNX export
    ("onnx_export", "x__default_kind*", 'read_text(encoding="UTF-8")', "the same codec"),
    ("onnx_export", "x_build_all*", ".astype(None)",
     "numpy's default dtype: astype(None) is astype(float64)"),
    ("onnx_export", "x_build_all*", ".run(None, {",
     "the LS, hybrid and study graphs have one output, params: the first of all outputs is it"),
    ("onnx_export", "x_build_all*", "convert_tree_models(",
     "the declared input width of a converted tree model is not carried into the combined "
     "graph (only its tree nodes are): the exported files are the same, byte for byte (held "
     "by the shipped-artifacts test)"),
    ("onnx_export", "x__default_kind*", "read_text(encoding=None)",
     "the locale's codec, UTF-8 on every machine of the project (C.UTF-8)"),
    # writers
    ("writers", "*", 'encoding="UTF-8"', "the same codec"),
    ("writers", "*", 'encode("UTF-8")', "the same codec"),
    ("writers", "*", 'decode("UTF-8")', "the same codec"),
    ("writers", "*", "read_text(encoding=None)",
     "the locale's codec, UTF-8 on every machine of the project (C.UTF-8)"),
    ("writers", "x_write_manifest*", "encoding=None)",
     "the locale's codec, UTF-8 on every machine of the project (C.UTF-8)"),
    ("writers", "x_write_manifest*", "-:encoding=\"utf-8\")",
     "the locale's codec, UTF-8 on every machine of the project (C.UTF-8)"),
    ("writers", "x_write_manifest*", "json.dumps(doc, indent=", _MANIFEST_LAYOUT),
    ("writers", "x_write_manifest*", "json.dumps(doc, sort_keys=True)", _MANIFEST_LAYOUT),
    ("writers", "x_read_bytes_bounded*", '"O_CLOEXEC", None)', _CLOEXEC),
    ("writers", "x_read_bytes_bounded*", '"O_CLOEXEC", 1)', _CLOEXEC),
    ("writers", "x_read_bytes_bounded*", '"O_CLOEXEC", )', _CLOEXEC),
    ("writers", "x_read_bytes_bounded*", '"XXO_CLOEXECXX"', _CLOEXEC),
    ("writers", "x_read_bytes_bounded*", '"o_cloexec"', _CLOEXEC),
    ("writers", "x_read_bytes_bounded*", 'getattr(None, "O_CLOEXEC"', _CLOEXEC),
    ("writers", "*", "secrets.token_hex(None)", "the length of the random suffix"),
    ("writers", "*", "secrets.token_hex(5)", "the length of the random suffix"),
    ("writers", "x_clean_stale_folders*", 'rsplit("-", )[-1]',
     "the last part after a split at every dash is the part after the last dash"),
    ("writers", "x_clean_stale_folders*", 'rsplit("-", 2)[-1]',
     "the last part after two splits from the right is the part after the last dash"),
    ("writers", "x_clean_stale_folders*", 'rsplit("-", 1)[+1]',
     "rsplit with maxsplit 1 gives two parts (the names always hold a dash): [1] is [-1]"),
    ("writers", "x_clean_stale_folders*", "shutil.rmtree(leftover, ",
     "the leftover is a folder this module made; removing it fails only on a permission "
     "problem, which a test run as its owner cannot produce"),
    ("writers", "x_clean_stale_folders*",
     "leftover.is_symlink() and not leftover.is_dir()",
     "a link or a file let through is never acted on: ownership_problem refuses a link, a "
     "file holds no marker or manifest, and rmtree refuses a link to a marked folder"),
    ("writers", "x__carries_marker*", "stream.read(len(text) + 2)",
     "any read of more than len(text) bytes tells the marker from a longer file alike; the "
     "read is bounded at len(text) + 1"),
    ("writers", "x__carries_marker*", "stream.read(None)",
     "a read of the whole file tells the marker from a longer file alike (unbounded: the "
     "shipped read stops at len(text) + 1)"),
    ("writers", "x_make_scratch_folder*", "shutil.rmtree(folder, ignore_errors=None)",
     "the folder this call made a moment ago holds at most the marker: its removal does not "
     "fail, so whether errors are ignored does not show"),
    ("writers", "x_make_scratch_folder*", "shutil.rmtree(folder, )",
     "the folder this call made a moment ago holds at most the marker: its removal does not "
     "fail, so whether errors are ignored does not show"),
    ("writers", "x_make_scratch_folder*", "shutil.rmtree(folder, ignore_errors=False)",
     "the folder this call made a moment ago holds at most the marker: its removal does not "
     "fail, so whether errors are ignored does not show"),
    ("writers", "x__write_manifest_lists*", "json.dumps(doc, indent=", _MANIFEST_LAYOUT),
    ("writers", "x__write_manifest_lists*", "json.dumps(doc, sort_keys=True)", _MANIFEST_LAYOUT),
    ("writers", "x_check_writable_folder*", 'handle.write(b"XX0XX")',
     "the probe's bytes are never read: the probe is removed right after its write"),
    ("writers", "x__held*", "folder: bool = False", _OPEN_FOLDER),
    ("writers", "x__held*", "os.O_RDONLY & (os.O_DIRECTORY", _OPEN_FOLDER),
    ("writers", "x__held*", "if (folder) and False else 0", _OPEN_FOLDER),
    ("writers", "x__held*", "if folder else 1))",
     "opens a temporary file write-only to try its lock: flock takes it on any descriptor; "
     "it differs only for a file its owner may not write, which a test run as root cannot "
     "produce"),
    ("writers", "x_hold_folder*", "os.O_RDONLY & os.O_DIRECTORY", _OPEN_FOLDER),
    ("writers", "x_file_ownership_problem*", "if (path.parent.is_dir()) or True else",
     "the manifest of a folder that does not exist (or is a file) is not found: "
     "_manifest_lists gives ({}, {}), the default"),
    ("writers", "x_file_ownership_problem*", 'os.O_RDONLY & getattr(os, "O_DIRECTORY"',
     _OPEN_FOLDER),
    ("writers", "x_file_ownership_problem*", 'getattr(None, "O_DIRECTORY"', _OPEN_FOLDER),
    ("writers", "x_file_ownership_problem*", '"O_DIRECTORY", None)', _OPEN_FOLDER),
    ("writers", "x_file_ownership_problem*", '"O_DIRECTORY", )', _OPEN_FOLDER),
    ("writers", "x_file_ownership_problem*", '"XXO_DIRECTORYXX"', _OPEN_FOLDER),
    ("writers", "x_file_ownership_problem*", '"o_directory"', _OPEN_FOLDER),
    ("writers", "x_file_ownership_problem*", '"O_DIRECTORY", 1)', _OPEN_FOLDER),
    ("writers", "x__is_our_temp_folder*", "stream.read(None)", _MARKER_READ),
    ("writers", "x__is_our_temp_folder*", "stream.read(65)", _MARKER_READ),
    ("writers", "x__is_our_temp_folder*", "        return True",
     "the marker was just found a regular file (not a link): opening it fails only when it "
     "vanished since (a race) or for lack of read permission, which a test run as root cannot "
     "produce"),
    ("writers", "x__shipped_models_folder*", "        return True",
     "Path.resolve() (not strict) raises no OSError on Python 3.11: it passes over a failing "
     "lstat, and a symbolic link loop raises RuntimeError"),
    ("writers", "x_remove_own_folder*", "if sys.version_info > (3, 12):", _PY311),
    ("writers", "x_remove_own_folder*", "if sys.version_info >= (4, 12):", _PY311),
    ("writers", "x_remove_own_folder*", "if sys.version_info >= (3, 13):", _PY311),
    ("writers", "x_remove_own_folder*", "onexc=", _PY311),
    ("writers", "x_remove_own_folder*", "=:                    shutil.rmtree(path, )", _PY311),
    ("writers", "x_remove_own_folder*", "if (isinstance(error, tuple)) or True else error", _PY311),
    ("writers", "x_remove_own_folder*", "if (isinstance(error, OSError)) or True else error",
     "shutil.rmtree and the unlinks report only OSErrors of the removal (its TypeError for a "
     "bad argument aside, and the folder is a path)"),
    ("writers", "x__remove_or_warn*", "if refused or folder.exists():",
     "it is called on the old results only, a folder the swap renamed there (never a link): "
     "remove_own_folder leaves it only where something was refused, and noted"),
    ("writers", "x_mark_scratch_folder*", "os.open(marker, NEW_FILE_FLAGS, )",
     "the marker's permission bits: the tests read it as its owner (root), whatever they are"),
    ("writers", "x_mark_scratch_folder*", "os.open(marker, NEW_FILE_FLAGS, 421)",
     "the marker's permission bits: the tests read it as its owner (root), whatever they are"),
    ("writers", "x__refuse_special_target*", 'target.name in ("XXXX", ".", "..")',
     "a path whose name is empty is '.', '' or '/': the current or the root folder, refused "
     "by the tests before it"),
    ("writers", "x__refuse_special_target*", 'target.name in ("", "XX.XX", "..")',
     "pathlib drops '.' components (Path('a/.') is Path('a'), Path('.').name is ''): no "
     "path's name is '.'"),
    ("writers", "x__refuse_special_target*", "if (target.parent.is_dir()) and False else",
     _NAME_MAX),
    ("writers", "x__refuse_special_target*", "if (target.parent.is_dir()) or True else",
     _NAME_MAX),
    ("writers", "x__refuse_special_target*", 'else "XX.XX", "PC_NAME_MAX"', _NAME_MAX),
    ("writers", "x__refuse_special_target*", '"XXPC_NAME_MAXXX"', _NAME_MAX),
    ("writers", "x__refuse_special_target*", '"pc_name_max"', _NAME_MAX),
    ("writers", "x__refuse_special_target*", "name_max = None", _NAME_MAX),
    ("writers", "x__refuse_special_target*", "name_max = 256", _NAME_MAX),
    ("writers", "x_clean_stale_temp_folders*", '[len(prefix):].split("-", )[0]', _FIRST_PART),
    ("writers", "x_clean_stale_temp_folders*", '[len(prefix):].split("-", 2)[0]', _FIRST_PART),
    ("writers", "x_clean_stale_temporary_files*", "_held(entry, folder=None)",
     "None is false, as False is: the same flags"),
    ("writers", "x_write_new_file*", "path.unlink(missing_ok=None)", _JUST_CREATED),
    ("writers", "x_write_new_file*", "path.unlink(missing_ok=False)", _JUST_CREATED),
    ("writers", "x_write_owned_set*", "=:    renamed = None",
     "the first value of renamed (before the loop sets it True) is only tested for truth: "
     "None is false, as False is"),
    # the default guard (ModelGuard, RecentData, the closed-loop check)
    ("model_guard", "xǁModelGuardǁ__init__*", 'self._used = ""',
     "no model is the empty string either: the first _model_in_use fills the cache as with None"),
    ("model_guard", "xǁModelGuardǁ_model_in_use*", "self._used = None", _CACHE),
    ("model_guard", "xǁRecentDataǁgram*", "regression = None  #", _CACHE),
    ("model_guard", "xǁRecentDataǁgram*", "self._regressions.get(None)", _CACHE),
    ("model_guard", "xǁModelGuardǁ_model_in_use*", "x_used - _OFFSETS_AND_ZERO", _JAC_SIGN),
    ("model_guard", "xǁModelGuardǁinformed_change*", "x_used - _OFFSETS,", _JAC_SIGN),
    ("model_guard", "xǁModelGuardǁ_model_in_use*", "jac = None", _JAC_AGAIN),
    ("model_guard", "xǁModelGuardǁcheck*", "self._supported(x, x_used, None, c_used)", _JAC_AGAIN),
    ("model_guard", "xǁModelGuardǁ_supported*", "x - x_used, None, floor", _JAC_AGAIN),
    ("model_guard", "xǁModelGuardǁ_bank_ok*", "bank_within_radius(None, kp, ki",
     "handed the ZOH ARX, bank_within_radius never reads the model"),
    ("model_guard", "xǁModelGuardǁ_bank_ok*", "None))",
     "without the ARX, bank_within_radius computes the same one from the model in use"),
    ("model_guard", "x_discrete_char_poly*", "if (arx is None) or True",
     "recomputing the ARX of the model gives the one the caller passed, to the bit"),
    ("model_guard", "xǁRecentDataǁgram*", "start: start - self._size", _MIRROR),
    ("model_guard", "xǁRecentDataǁobserve*", "flat[i - off]", _MIRROR),
    ("model_guard", "xǁRecentDataǁobserve*", "flat[i + 1 - off]", _MIRROR),
    ("model_guard", "xǁRecentDataǁ__init__*", "np.zeros((3 * self._size, 2))",
     "a larger buffer: rows are written at j and j + size and read from [start, start + size),"
     " all within the first 2 x size rows"),
    ("model_guard", "xǁRecentDataǁgram*", "rows <= self.window_rows",
     "at rows == window_rows the slice w[0:] is the whole window: the same rows"),
    ("model_guard", "xǁModelGuardǁ_largest_change*", "math.isnan(sum(changes))) and False",
     "the log-coefficients compared are finite (the physical test refuses anything else "
     "first), so no change is NaN"),
    ("model_guard", "xǁModelGuardǁ_bank_ok*", "-:self._model_in_use()[3]))",
     "without the ARX, bank_within_radius computes the same one from the model in use"),
    ("model_guard", "x_cubic_roots_within*", "if not c3 >= 0.0:",
     "differs only at c3 = 0 (or -0.0), where the test goes on to abs(c0) < c3, false for "
     "every c0 (abs(c0) >= 0, NaN compares false): False either way"),
    ("model_guard", "x_cubic_roots_within*", "abs(c0) <= c3",
     "differs only at abs(c0) == c3, where c0 * c0 == c3 * c3 exactly (the same magnitude "
     "squared), so the last inequality reads 0 > abs(...), false: False either way"),
    ("model_guard", "xǁRecentDataǁ__init__*", "reshape(-2)",
     "numpy (2.4, no warning) takes any negative size in reshape as the one to infer: the "
     "same flat view of the buffer"),
    ("model_guard", "xǁModelGuardǁ_supported*", 'informed_full = ""',
     "the first window tried is always the whole one (_recent_rows starts with window_rows), "
     "which sets all three before any is read"),
    ("model_guard", "xǁModelGuardǁ_supported*", "if (rows == full) and False else",
     "at rows == full, rows * _floor_row is window_rows * _floor_row, the very product "
     "_floor holds"),
    ("model_guard", "xǁModelGuardǁ_supported*", "self.informed_change(gram, None, x - x_used",
     "informed_change reads x_used only to compute the Jacobian when none is given, and "
     "_supported always passes check's (from _model_in_use, never None)"),
    # sweep store
    ("sweep_store", "x_write_atomically*", "uuid.uuid4().hex[:9]",
     "the length of the temporary file's random suffix"),
    ("sweep_store", "xǁCaseStoreǁload*", 'read_text(encoding="UTF-8")', "the same codec"),
    ("sweep_store", "xǁCaseStoreǁsave*", '.encode("UTF-8")', "the same codec"),
    ("sweep_store", "xǁCaseStoreǁload*", 'MAX_RECORD_BYTES, None)', _SWALLOWED_MESSAGE),
    ("sweep_store", "xǁCaseStoreǁload*", 'MAX_RECORD_BYTES, )', _SWALLOWED_MESSAGE),
    ("sweep_store", "xǁCaseStoreǁload*", 'XXcase recordXX', _SWALLOWED_MESSAGE),
    ("sweep_store", "xǁCaseStoreǁload*", 'CASE RECORD', _SWALLOWED_MESSAGE),
    ("sweep_store", "xǁCaseStoreǁload*", "read_text(encoding=None)",
     "the locale's codec, UTF-8 on every machine of the project (C.UTF-8)"),
    ("guard", "x_guard_threshold*", 'read_text(encoding="UTF-8")', "the same codec"),
    ("guard", "xǁEstimateGuardǁplausible*", "model.a1 < 0 or model.a0 <= 0",
     "a1 = 0 with a0 > 0 gives complex poles (refused just before), with a0 <= 0 the a0 test "
     "refuses it: a1 == 0 never reaches this line's verdict"),
    ("sweep_store", "x_run_sweep*", "bar.", "the progress bar only draws on stderr"),
    ("sweep_store", "x_run_sweep*", "_progress_bar(", "the progress bar only draws on stderr"),
    ("sweep_store", "x_run_sweep*", "progress: bool = False",
     "the default of the progress bar (every caller passes it): it only draws on stderr"),
    ("guard", "x_guard_threshold*", "read_text(encoding=None)",
     "the locale's codec, UTF-8 on every machine of the project (C.UTF-8)"),
    # adaptation
    ("adaptation", "x__check_estimate*", "if -estimate.b0 * estimate.b1 >= 0:",
     "b0 / b1 and b0 * b1 have the same sign (b1 != 0 here): the same verdict"),
    ("adaptation", "x__check_estimate*", "if -estimate.b0 / estimate.b1 > 0:",
     "the quotient is 0 only for b0 = 0, refused just before"),
    ("adaptation", "x_*", "np.asarray(num, None)", _INT_COEFFICIENTS),
    ("adaptation", "x_*", "np.asarray(num, )", _INT_COEFFICIENTS),
    ("adaptation", "x_*", "np.asarray(den, None)", _INT_COEFFICIENTS),
    ("adaptation", "x_*", "np.asarray(den, )", _INT_COEFFICIENTS),
    ("adaptation", "x_*", "np.asarray(c_full.num[0][0], None)", _INT_COEFFICIENTS),
    ("adaptation", "x_*", "np.asarray(c_full.num[0][0], )", _INT_COEFFICIENTS),
    ("adaptation", "x_*", "np.asarray(c_full.den[0][0], None)", _INT_COEFFICIENTS),
    ("adaptation", "x_*", "np.asarray(c_full.den[0][0], )", _INT_COEFFICIENTS),
    ("adaptation", "x_*", "np.atleast_2d(np.asarray(x, None))", _INT_COEFFICIENTS),
    ("adaptation", "x_*", "np.atleast_2d(np.asarray(x, ))", _INT_COEFFICIENTS),
    ("adaptation", "x_hankel_singular_values*", "solve_continuous_lyapunov(a, +b @ b.T)",
     "one Gramian negated negates the product's eigenvalues: their magnitudes, which are "
     "taken, are the same"),
    ("adaptation", "x_hankel_singular_values*", "solve_continuous_lyapunov(a.T, +c.T @ c)",
     "one Gramian negated negates the product's eigenvalues: their magnitudes, which are "
     "taken, are the same"),
    ("adaptation", "x_balanced_reduction*", "if hsv[-1] < 1e-12 * hsv[0]:",
     "the smallest value is exactly at the bound only by accident of rounding"),
    ("adaptation", "x_adapt_controller*", "stable.D, None, method)",
     "order None keeps every state, whose singular values are the same, and leaves D (truncate) "
     "or eliminates them all at steady state (matchdc): the order-0 figures either way"),
    ("adaptation", "x_adapt_controller*", "sample_time_s, )",
     "python-control's sample_system defaults to the zero-order hold"),
    # the Kalman filter's float64 reference
    ("kalman_reference", "x*", ".reshape(-2)",
     "numpy takes any negative size as the one unknown dimension: the same 16 values"),
    ("kalman_reference", "x_*", "[20:25]",
     "a slice past the end of the 24-element state is the same slice"),
    ("kalman_reference", "x_block_update*", "if np.any(step) else 2.0",
     "the else branch is the zero step's, whose share min(1, 2) is 1 as min(1, 1) is"),
    ("kalman_reference", "x_*", "np.asarray(x, None)", _INT_COEFFICIENTS),
    ("kalman_reference", "x_*", "np.asarray(x, )", _INT_COEFFICIENTS),
    ("kalman_reference", "x_equation_error_coefficients*", "disc > 0.0",
     "at a discriminant of exactly 0 both branches give 1 and 0 (cosh 0 = cos 0, sinh 0 = "
     "sin 0): the same coefficients"),
    ("kalman_reference", "x_equation_error_coefficients*", ">= 1e-8",
     "at w T exactly 1e-8 both limits agree to rounding (sin(wT) / w = T (1 - (wT)^2 / 6))"),
    ("kalman_reference", "x_equation_error_coefficients*", "(wt > 1.00000001).all()",
     "the fast path skipped leaves the general one, which selects the same quotient"),
    ("kalman_reference", "x_equation_error_coefficients*", "np.where(w > 0.0, w, 2.0)",
     "the placeholder divisor is used only where w = 0, where w T <= 1e-8 selects T instead"),
    ("kalman_reference", "x_equation_error_coefficients*", "np.where(w >= 0.0, w, 1.0)",
     "a zero w divides by zero only where w T <= 1e-8 selects T instead"),
    ("kalman_reference", "x_robust_weight*", "z < ROBUST_KAPPA",
     "at z = kappa exactly the weight kappa / z is 1 either way"),
    # the H-infinity norm and b(G, K)
    ("hinf", "x_*", "n = a.shape[1]", _SQUARE),
    ("hinf", "x_four_block_closed_loop*", "ag.shape[1]", _SQUARE),
    ("hinf", "x_four_block_closed_loop*", "ak.shape[1]", _SQUARE),
    ("hinf", "x__matrices*", "np.asarray(x, None)", _LTI_FLOAT),
    ("hinf", "x__matrices*", "np.asarray(x, )", _LTI_FLOAT),
    ("hinf", "x__imaginary_eigenvalues*", "if (eigenvalues.size) or True else 1.0",
     _NONEMPTY_HAMILTONIAN),
    ("hinf", "x__imaginary_eigenvalues*", "if eigenvalues.size else 2.0", _NONEMPTY_HAMILTONIAN),
    ("hinf", "x__imaginary_eigenvalues*", "scale = max(2.0,",
     "the floor of the axis tolerance's scale (1 or 2) decides only for an eigenvalue whose real "
     "part lies between 1e-7 and 2e-7 in a Hamiltonian whose eigenvalues are all below 2 in "
     "magnitude, where neither verdict is well conditioned"),
    ("hinf", "x__imaginary_eigenvalues*", "near: bool = True) -> np.ndarray",
     "the near-axis test everywhere: its candidates include the strict ones and sigma is "
     "evaluated exactly at each, so a false one only costs an evaluation; the loop ends as "
     "before, without a candidate or at the stop test (the same figures on 300 random systems "
     "and the resonances)"),
    ("hinf", "x__imaginary_eigenvalues*", "if (eigenvalues.size) and False else 1.0",
     _STRICT_UNSCALED),
    ("hinf", "x__imaginary_eigenvalues*", "<= 1e-7 / scale", _STRICT_UNSCALED),
    ("hinf", "x__imaginary_eigenvalues*",
     "np.abs(eigenvalues.real) < NEAR_AXIS_RTOL * np.abs(eigenvalues)",
     "an eigenvalue exactly 1 % relative off the axis: an accident of rounding, not a case"),
    ("hinf", "x_hinf_norm__mutmut_*", "gamma = (1.0 + 3.0 * rtol) * gamma_low",
     "the level 3 rtol above gamma_low instead of 2: with the near-axis candidates the iteration "
     "ends at the stop test with gamma_low at the peak, so the margin decides nothing beyond the "
     "stated accuracy (at most 1.2e-10 relative on 300 random systems, none outside 2 rtol on "
     "700 resonances)"),
    ("hinf", "x__imaginary_eigenvalues*", "np.abs(eigenvalues.real) < 1e-7 * scale",
     "an eigenvalue's real part exactly at the tolerance: an accident of rounding, not a case"),
    ("hinf", "x__imaginary_eigenvalues*", "on_axis = None", _EVERY_EIGENVALUE),
    ("hinf", "x__imaginary_eigenvalues*", "<= 1.0000001 * scale", _EVERY_EIGENVALUE),
    ("hinf", "x__imaginary_eigenvalues*", "omegas[omegas > 0]",
     "drops only a frequency of exactly 0 (an eigenvalue taken as on the axis with no imaginary "
     "part): sigma(G(0)) <= gamma_low < level, so w = 0 is no crossing and the interval below "
     "the first crossing lies below the level; its midpoint never decides the step"),
    ("hinf", "x__imaginary_eigenvalues*", "omegas[omegas >= 0], 13)",
     "the rounding only merges equal frequencies (a conjugate pair's); two frequencies within "
     "1e-12 of each other left unmerged have a midpoint at the same frequency"),
    ("hinf", "x_hinf_norm__mutmut_*", 'return float("INF")', "float() reads 'INF' as 'inf'"),
    ("hinf", "x_hinf_norm__mutmut_*", "for _ in range(101):",
     "the iteration converges quadratically: at most 16 steps on 300 random systems and the "
     "resonances, never near the cap of 100"),
    ("hinf", "x_hinf_norm__mutmut_*", "(omegas[:+1] + omegas[1:])",
     "pairs the first crossing with every later one: the first midpoint is still that of the "
     "first interval above the level (sigma(0) <= gamma_low lies below it), so each step still "
     "raises gamma_low while the level is crossed and the loop still ends only when it is not: "
     "the same bound, in more steps"),
    ("hinf", "x_hinf_norm__mutmut_*", "if not best >= gamma_low * (1.0 + rtol):",
     "the best midpoint exactly at gamma_low (1 + rtol): an accident of rounding, not a case"),
    ("hinf", "x_hinf_norm__mutmut_*", "if not best > gamma_low / (1.0 + rtol):", _STOP_TEST),
    ("hinf", "x_hinf_norm__mutmut_*", "if not best > gamma_low * (1.0 - rtol):", _STOP_TEST),
    ("hinf", "x_hinf_norm__mutmut_*", "if not best > gamma_low * (2.0 + rtol):",
     "the strict pass's stop test made so strict that the near-axis pass always follows it: its "
     "candidates include the strict ones (all but eigenvalues below 1e-5 of the largest in "
     "magnitude, far below any crossing of these systems) and sigma is evaluated exactly at "
     "each, so the step and the end are the same (on the near pass's own test the same mutant "
     "is killed)"),
    ("hinf", "x_hinf_norm__mutmut_*", "best = _best_at_crossings(a, b, c, d, gamma, near=None)",
     "near=None is falsy: the strict test, as near=False"),
    ("hinf", "x_hinf_norm__mutmut_*", "best = _best_at_crossings(a, b, c, d, gamma, near=True)",
     "the near-axis candidates first: they include the strict ones (but eigenvalues below 1e-5 of "
     "the largest in magnitude) and sigma is evaluated exactly at each, so a false one only "
     "costs an evaluation: the same steps and end (as the near-axis test made the default, "
     "above)"),
    ("hinf", "x_stability_margin*", "np.max(np.linalg.eigvals(a).real) > -1e-12",
     "a closed-loop pole exactly at -1e-12: an accident of rounding, not a case"),
    # the PI reduction
    ("reduction", "x_controller_step_response*", "control.ss(controller), )",
     "python-control's feedback defaults to unit negative feedback (sys2 = 1, sign = -1): the "
     "same loop"),
    ("reduction", "x_modal_step_responses*", "b[..., None].astype(None)", _COMPLEX_SOLVE),
    ("reduction", "x_*", 'np.einsum("I,PIJ->PJ"', _EINSUM_CASE),
    ("reduction", "x_*", 'np.einsum("P', _EINSUM_CASE),
    ("reduction", "x_modal_step_responses*", "np.linalg.cond(vectors) <= 1e8",
     "a row whose eigenvectors' condition number is exactly 1e8: an accident of rounding"),
    ("reduction", "x_modal_step_responses*", "np.linalg.cond(vectors) < 100000001.0",
     "moves the conditioning cut by 1e-8 relative: only a row conditioned between 1e8 and "
     "1e8 + 1, computed validly by either form there"),
    ("reduction", "x_step_fit_error*", "np.flatnonzero(~ok | ~unstable)",
     "steps every stable row in time, not only the ill-conditioned ones: the two forms agree to "
     "1e-10 (tests/test_reduction.py), far inside any fit compared"),
    ("reduction", "x_pi_closed_loop_matrices*", "np.asarray(kp, None)", _INT_COEFFICIENTS),
    ("reduction", "x_pi_closed_loop_matrices*", "np.asarray(kp, )", _INT_COEFFICIENTS),
    ("reduction", "x_pi_closed_loop_matrices*", "np.asarray(ki, None)", _INT_COEFFICIENTS),
    ("reduction", "x_pi_closed_loop_matrices*", "np.asarray(ki, )", _INT_COEFFICIENTS),
    ("reduction", "x_step_responses*", "with np.errstate(",
     "numpy's einsum raises no floating-point warning, and the additions after it only carry "
     "inf and nan along: a growing row warns of nothing with or without the errstate"),
    ("reduction", "x_reduce_to_pi*", "-:vectorized=True,",
     "vectorised or one at a time, differential evolution evaluates the same population in the "
     "same order ('deferred' updating): the same result, in more calls"),
    ("reduction", "x_reduce_to_pi*", '-:updating="deferred",',
     "scipy's differential evolution updates a vectorised population deferred in any case"),
    ("reduction", "x_reduce_to_pi*", "maxiter: int = 61,", _GENERATION_CAP),
    ("reduction", "x_reduce_to_pi*", "-:maxiter=maxiter,", _GENERATION_CAP),
    ("reduction", "x_reduce_to_pi*", "-:polish=True,",
     "without the final L-BFGS-B polish the search ends at the same minimum to the fit's "
     "flatness: the f and m gains unchanged, the s kp 3.5e-6 relative off with its fit 1.5e-10 "
     "relative above, the same to the 6 digits the summary keeps"),
    ("reduction", "x_reduce_to_pi*", "np.asarray(params, None)",
     "differential evolution hands the cost float arrays: the cast changes nothing"),
    ("reduction", "x_reduce_to_pi*", "np.asarray(params, )",
     "differential evolution hands the cost float arrays: the cast changes nothing"),
    # the Glover-McFarlane synthesis
    ("loopshaping", "x_*", "n = a.shape[1]", _SQUARE),
    ("loopshaping", "x_design_loop_shaping*", "np.asarray(k.A).shape[1]", _SQUARE),
    ("loopshaping", "x_central_controller*", "np.asarray(m, None)", _LTI_FLOAT),
    ("loopshaping", "x_central_controller*", "np.asarray(m, )", _LTI_FLOAT),
    ("loopshaping", "x__roots*", "np.asarray(poly, None)", _ROOTS_FLOAT),
    ("loopshaping", "x__roots*", "np.asarray(poly, )", _ROOTS_FLOAT),
    ("loopshaping", "x_ncf_riccati*", "np.asarray(x, None)", _RICCATI_FLOAT),
    ("loopshaping", "x_ncf_riccati*", "np.asarray(x, )", _RICCATI_FLOAT),
    ("loopshaping", "x__roots*", '"F")', "numpy's trim_zeros reads its trim argument in either case"),
    ("loopshaping", "x__roots*", "if (poly.size > 1) or True else", _NO_ROOTS),
    ("loopshaping", "x__roots*", "if poly.size >= 1 else", _NO_ROOTS),
    ("loopshaping", "x__check_no_cancellation*", "abs(z - p) < rtol * max(1.0, abs(p))",
     "a zero exactly 1e-6 relative from a pole: an accident of rounding, not a case"),
    ("loopshaping", "x__check_no_cancellation*", "rtol * max(2.0, abs(p))",
     "the floor of the cancellation tolerance (1 or 2 times 1e-6) matters only for a zero "
     "between 1e-6 and 2e-6 from a pole below 2 rad/s, a near-cancellation either way"),
    ("loopshaping", "x__check_stabilisable_detectable*", "lam.real <= -1e-9 * max(1.0, abs(lam))",
     "a mode exactly 1e-9 relative left of the axis: an accident of rounding, not a case"),
    ("loopshaping", "x__check_stabilisable_detectable*", "-1e-9 * max(2.0, abs(lam))",
     "the floor of the axis tolerance (1 or 2 times 1e-9) matters only for a mode between 1e-9 "
     "and 2e-9 left of the axis below 2 rad/s, on the axis either way to that accuracy"),
    ("loopshaping", "x__check_stabilisable_detectable*", "tol = 1e-9 * max(2.0, np.linalg.norm(a))",
     "the floor of the rank tolerance (1 or 2 times 1e-9) matters only for a shaped plant with "
     "||A|| < 2 and a mode reached or seen through between 1e-9 and 2e-9 of it"),
    ("loopshaping", "x_central_controller*", "if not gamma >= gamma_min * (1 + 1e-9):",
     "gamma exactly gamma_min (1 + 1e-9): an accident of rounding, not a case"),
    ("loopshaping", "x_design_loop_shaping*", "central_controller(gs, gamma, None, z)", _RICCATI_AGAIN),
    ("loopshaping", "x_design_loop_shaping*", "central_controller(gs, gamma, x, None)", _RICCATI_AGAIN),
    ("loopshaping", "x_design_loop_shaping*", "central_controller(gs, gamma, z)", _RICCATI_AGAIN),
    ("loopshaping", "x_design_loop_shaping*", "central_controller(gs, gamma, x, )", _RICCATI_AGAIN),
    ("loopshaping", "x_design_loop_shaping*",
     "plant_tf = plant if (isinstance(plant, control.TransferFunction)) or True",
     "stability_margin takes the PlantModel itself (as its transfer function): the same b"),
    # a plant FMU of its own interface: [plant] read and checked
    ("plain_fmu", "x__check_declared_units*", "_UNIT_NAMES.get(unit, (None, 2.0))",
     "the factor of a unit neither defined nor known by name is never used: its exponents "
     "(None) are not the loop's, so the next line goes on to the next variable"),
    ("plain_fmu", "x__check_declared_units*", "math.isclose(needed, 1.0, )",
     "math.isclose's default rel_tol is 1e-9, the one given"),
    ("plain_fmu", "x__parse_plant*", 'schema.table(doc, "plant", None), where)',
     "the same [plant] was read from the same doc by schema.table at the top of _parse_plant, "
     "which refuses one that is not a table: this call returns it and never uses where"),
    # the plant FMU run through its binding
    ("plain_fmu_plant", "xǁFmuPlantǁ__init__*", "self._log_count = 1",
     "the log count is only ever compared with itself as read before a call (mark = "
     "_log_count; fresh = _log_count > mark): counting from 1 or 0 gives the same answers"),
    ("plain_fmu_plant", "xǁFmuPlantǁ__init__*", "self._closed = None",
     "_closed is only tested for truth (if self._closed) and close() sets it True: None is "
     "False there"),
    ("plain_fmu_plant", "xǁFmuPlantǁtrue_model*", "values[:5]",
     "zip stops at the shorter: the four coefficient names take the first four values whether "
     "four or five are handed"),
    # the pre-compensator
    ("precompensator", "x_zoh_response_at*", "gamma.astype(None)", _COMPLEX_SOLVE),
    # the drift suite's measures
    ("drift_measures", "x_case_scores*", "steady = t > score_from_s - 1e-9", _BOUND_1E9),
    ("drift_measures", "x_case_scores*", "window = (t > edge - 1e-9)", _BOUND_1E9),
    ("drift_measures", "x_case_scores*", "(t <= edge + ref.period_s / 2 - 1e-9)", _BOUND_1E9),
    ("drift_measures", "x_case_scores*", "if e > score_from_s - 1e-9]", _BOUND_1E9),
    ("drift_measures", "x_case_scores*", "if (t.size) or True else 0.0",
     "a run holds at least its first sample (the master records sample 0 before anything "
     "can stop it): t is never empty"),
    ("drift_measures", "x_case_scores*", "if t.size else 1.0",
     "a run holds at least its first sample (the master records sample 0 before anything "
     "can stop it): t is never empty"),
    ("drift_measures", "x_case_verdict*", "abs(cs - oracle) >= 1e-12",
     "the two figures exactly 1e-12 apart: an accident of rounding, not a case"),
    ("drift_measures", "x_case_verdict*", '"worse_met": versus_worse < WORSE_MAX',
     "me / worse - 1 is never exactly 0.02 in floating point (1.02 - 1 rounds above it)"),
    ("drift_measures", "x_rising_edges_s*", "while t <= duration_s - 1e-9:", _BOUND_1E9),
    ("drift_measures", "x_update_margins*", "break  # adopted at the last step",
     "models_in_use is in sample order: after one beyond the run, every later one is too"),
    ("drift_measures", "x_update_margins*", "true_model_at(None, ts, i, config)",
     "with the config given, true_model_at does not read the scenario"),
    ("drift_measures", "x_update_margins*", "true_model_at(scenario, ts, i, None)",
     "without the config, true_model_at builds the same one from the scenario"),
    ("drift_measures", "x_update_margins*", "true_model_at(scenario, ts, i, )",
     "without the config, true_model_at builds the same one from the scenario"),
    ("drift_measures", "x_update_margins*", "config = None",
     "without the config, true_model_at builds the same one from the scenario"),
    ("drift_measures", "x_update_margins*", "if gap_before < b_min else",
     "a nu-gap exactly at b_min: an accident of rounding, not a case"),
    # the references
    ("signals", "x_binary_dither_um*", "float(amplitude_um) / signs",
     "the signs are +1 and -1: dividing by them is multiplying by them, exactly"),
    ("signals", "x_binary_dither_um*", "signs.astype(None)", "astype(None) is astype(float64)"),
    ("signals", "x_binary_dither_um*", "integers(2, size=samples)",
     "integers(2) draws from [0, 2) as integers(0, 2) does: the same stream, seed for seed"),
    ("signals", "x_level_before_start_um*", "samples(np.zeros(2))[0]",
     "the first of r at (0, 0) is r(0)"),
    ("signals", "xǁCsvTableǁsamples*", "np.asarray(t_s, dtype=None)",
     "np.interp evaluates its x in float64 whatever its dtype (its result is float64 too)"),
    ("signals", "xǁCsvTableǁsamples*", "np.asarray(t_s, )",
     "np.interp evaluates its x in float64 whatever its dtype (its result is float64 too)"),
    ("signals", "xǁSquareǁsamples*", "(t_s + 1e-9 > self.first_rise_s)", _BOUND_1E9),
    ("signals", "xǁSquareǁsamples*", "(phase_s <= self.period_s / 2.0)", _BOUND_1E9),
    ("signals", "xǁStepǁsamples*", "t_s + 1e-9 > self.time_s", _BOUND_1E9),
    # the PI bank and the pre-compensator bank
    ("controllers", "x__first_order_maps*", "if length >= 1:",
     "at length 1 the slice h[1:1] is empty: the assignment writes nothing"),
    ("controllers", "x__first_order_maps*", "h = np.zeros(length + 2)",
     "only h[0 .. length] is indexed (_lower_lags gives lags below length, or length for the "
     "zeros): one more zero at the end is never read"),
    ("controllers", "xǁPrecompensatorBankǁ__init__*", "self._deviation = None",
     "np.subtract(..., out=None) returns a new array of the same values: the buffer only "
     "saves an allocation a sample"),
    ("controllers", "xǁPrecompensatorBankǁfilter_ahead*", "self._offset_um, out=None)",
     "np.subtract(..., out=None) returns a new array of the same values: the buffer only "
     "saves an allocation a sample"),
    ("controllers", "xǁPrecompensatorBankǁfilter_ahead*", "np.subtract(r_future_um, "
     "self._offset_um, )",
     "np.subtract(...) returns a new array of the same values: the buffer only saves an "
     "allocation a sample"),
    ("controllers", "xǁPrecompensatorBankǁ__init__*", "self._input_maps: list[np.ndarray] = None",
     _UNTIL_SET_MODEL),
    ("controllers", "xǁPrecompensatorBankǁ__init__*", "self._state_maps: list[np.ndarray] = None",
     _UNTIL_SET_MODEL),
    ("controllers", "xǁPrecompensatorBankǁ__init__*",
     "self._coefficients: list[tuple[float, float, float]] = None", _UNTIL_SET_MODEL),
    ("controllers", "xǁPrecompensatorBankǁset_model*", "if id(None) not in done:",
     "discretises every design again instead of once per distinct one: the same figures, a "
     "little more work at each model change"),
    # the master
    ("master", "x__hold_rows*", "np.arange(written.size), -2)",
     "-2 marks a row not written as -1 does: below 0, so not held, and below every row index "
     "in the running maximum"),
    ("master", "x__run__mutmut_*", "estimated_at = np.zeros(steps, dtype=None)", _FLAGS),
    ("master", "x__run__mutmut_*", "estimated_at = np.zeros(steps, )", _FLAGS),
    ("master", "x_record_estimation*", "written = np.zeros(steps, dtype=None)", _FLAGS),
    ("master", "x_record_estimation*", "written = np.zeros(steps, )", _FLAGS),
    ("master", "x_estimator_feed_problem*", '"v_lag_samples", None)', _LAG_DEFAULT),
    ("master", "x_estimator_feed_problem*", "None if (ahead) or True else 1", _LAG_DEFAULT),
    ("master", "x_estimator_feed_problem*", "None if ahead else 2", _LAG_DEFAULT),
    ("master", "x_run_master*", 'threadpool_limits(limits=1, user_api=None)', _ALL_POOLS),
    ("master", "x_run_master*", "threadpool_limits(limits=1, )", _ALL_POOLS),
]


# --------------------------------------------------------------------------------------------
# Running mutmut in a scratch copy


def _tracked_files() -> list[str]:
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True)
    return [name for name in out.stdout.decode().split("\0") if name]


def _scratch_copy(folder: Path) -> None:
    for name in _tracked_files():
        source = ROOT / name
        if source.is_file():
            target = folder / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)


def _mutmut_config(group: Group) -> str:
    def toml_list(items) -> str:
        return "[" + ", ".join(f'"{item}"' for item in items) + "]"

    return (
        "\n[tool.mutmut]\n"
        'source_paths = ["cosim/"]\n'
        f"only_mutate = {toml_list([group.source])}\n"
        'also_copy = ["models/", "scenarios/", "fmus/", "docs/", "README.md"]\n'
        f"pytest_add_cli_args_test_selection = {toml_list(group.tests)}\n"
        f"pytest_add_cli_args = {toml_list(['-p', 'no:cacheprovider', '-q', *group.pytest_args])}\n"
        f"timeout_constant = {group.timeout_constant_s}\n"
    )


def _module_name(source: str) -> str:
    return source[:-3].replace("/", ".")


def _mutmut(folder: Path, *args: str, timeout_s: float = 7200.0, extra_env=()) -> str:
    command = [shutil.which("mutmut") or "mutmut", *args]
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1", **dict(extra_env))
    result = subprocess.run(command, cwd=folder, capture_output=True, text=True,
                            timeout=timeout_s, env=env)
    if result.returncode not in (0, 1):
        raise RuntimeError(f"mutmut {' '.join(args)} failed ({result.returncode}):\n"
                           f"{result.stdout[-3000:]}\n{result.stderr[-3000:]}")
    return result.stdout


_RESULT_LINE = re.compile(r"^\s*(\S+): (.+)$")


def _statuses(folder: Path, patterns: list[str]) -> dict[str, str]:
    out = _mutmut(folder, "results", "--all", "true")
    statuses = {}
    for line in out.splitlines():
        match = _RESULT_LINE.match(line)
        if match and any(fnmatch.fnmatch(match.group(1), p) for p in patterns):
            statuses[match.group(1)] = match.group(2).strip()
    return statuses


def _diff(folder: Path, name: str) -> str:
    out = _mutmut(folder, "show", name)
    return "\n".join(line for line in out.splitlines()
                     if line.startswith(("-", "+")) and not line.startswith(("---", "+++")))


def _equivalence(group_name: str, name: str, diff: str) -> str | None:
    """The reason from ``EQUIVALENT`` that matches the mutant, or None.  The text is sought in
    the mutant's added lines, or, written ``"-:text"``, in its removed lines (for a mutant that
    only deletes an argument line), or, written ``"=:text"``, must be one whole added line
    (for a line that is also part of another, distinguishable mutant's line)."""
    function = name.rsplit(".", 1)[-1]
    added = "\n".join(line[1:] for line in diff.splitlines() if line.startswith("+"))
    removed = "\n".join(line[1:] for line in diff.splitlines() if line.startswith("-"))
    for group, pattern, text, reason in EQUIVALENT:
        if group != group_name or not fnmatch.fnmatch(function, pattern):
            continue
        if text.startswith("-:") and text[2:] in removed:
            return reason
        if text.startswith("=:") and text[2:] in added.splitlines():
            return reason
        if not text.startswith(("-:", "=:")) and text in added:
            return reason
    return None


@dataclass
class Outcome:
    name: str
    total: int
    killed: int
    equivalent: list[tuple[str, str, str]]
    survivors: list[tuple[str, str, str]]
    seconds: float

    @property
    def score_pct(self) -> float:
        counted = self.total - len(self.equivalent)
        return 100.0 * self.killed / counted if counted else 100.0


def run_group(name: str, group: Group, workers: int, keep: bool,
              only: list[str] | None = None) -> Outcome:
    start = time.perf_counter()
    folder = Path(tempfile.mkdtemp(prefix=f"cosim-mutation-{name}-"))
    try:
        _scratch_copy(folder)
        with open(folder / "pyproject.toml", "a", encoding="utf-8") as handle:
            handle.write(_mutmut_config(group))
        patterns = [f"{_module_name(group.source)}.{f}" for f in group.functions]
        if only:  # a re-check of some mutants (e.g. the survivors of a previous run)
            patterns = [p for p in only if any(fnmatch.fnmatch(p, q) for q in patterns)]
        log = _mutmut(folder, "run", "--max-children", str(workers), *patterns,
                      extra_env=group.env)
        statuses = _statuses(folder, patterns)
        if statuses and all(status == "not checked" for status in statuses.values()):
            tail = log.replace("\r", "\n")[-3000:]
            raise RuntimeError(f"[{name}] mutmut checked no mutant (did the tests pass in the "
                               f"scratch copy?):\n{tail}")
        killed = sum(status in KILLED for status in statuses.values())
        equivalent, survivors = [], []
        for mutant, status in sorted(statuses.items()):
            if status in KILLED:
                continue
            diff = _diff(folder, mutant)
            reason = _equivalence(name, mutant, diff)
            (equivalent if reason else survivors).append((mutant, status, reason or diff))
        return Outcome(name, len(statuses), killed, equivalent, survivors,
                       time.perf_counter() - start)
    finally:
        if keep:
            print(f"[{name}] scratch copy kept in {folder}", file=sys.stderr)
        else:
            shutil.rmtree(folder, ignore_errors=True)


def report(outcome: Outcome, verbose_equivalent: bool) -> None:
    print(f"\n## {outcome.name}: {outcome.killed} of {outcome.total - len(outcome.equivalent)} "
          f"non-equivalent mutants killed = {outcome.score_pct:.1f} % "
          f"({outcome.total} mutants, {len(outcome.equivalent)} equivalent, "
          f"{len(outcome.survivors)} surviving; {outcome.seconds:.0f} s)")
    if verbose_equivalent:
        for mutant, _, reason in outcome.equivalent:
            print(f"  equivalent {mutant}: {reason}")
    for mutant, status, diff in outcome.survivors:
        print(f"  {status} {mutant}:")
        for line in diff.splitlines():
            print(f"      {line}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("groups", nargs="*", help=f"default: all of {', '.join(GROUPS)}")
    parser.add_argument("--workers", type=int, default=1, help="mutmut --max-children (1)")
    parser.add_argument("--list", action="store_true", help="print the groups and exit")
    parser.add_argument("--equivalent", action="store_true",
                        help="also print each equivalent mutant with its reason")
    parser.add_argument("--keep", action="store_true", help="keep the scratch copies")
    parser.add_argument("--only", nargs="+", metavar="MUTANT",
                        help="run only these mutants (full mutmut names) of the groups")
    args = parser.parse_args(argv)
    if args.list:
        for name, group in GROUPS.items():
            print(f"{name}: {group.source} [{', '.join(group.functions)}] <- "
                  f"{', '.join(group.tests)}")
        return 0
    unknown = [g for g in args.groups if g not in GROUPS]
    if unknown:
        parser.error(f"unknown group(s) {unknown}; expected some of {', '.join(GROUPS)}")
    outcomes = []
    for name in args.groups or list(GROUPS):
        outcome = run_group(name, GROUPS[name], args.workers, args.keep, args.only)
        report(outcome, args.equivalent)
        outcomes.append(outcome)
        sys.stdout.flush()
    total = sum(o.total for o in outcomes)
    equivalent = sum(len(o.equivalent) for o in outcomes)
    killed = sum(o.killed for o in outcomes)
    seconds = sum(o.seconds for o in outcomes)
    score = 100.0 * killed / (total - equivalent) if total > equivalent else 100.0
    print(f"\nTotal: {killed} of {total - equivalent} non-equivalent mutants killed = "
          f"{score:.1f} % ({total} mutants, {equivalent} equivalent; {seconds:.0f} s; "
          f"target >= {TARGET_PCT:g} % per group)")
    return 0 if all(o.score_pct >= TARGET_PCT for o in outcomes) else 1


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "mutation.py"))
