"""`cosim run`: shipped scenarios, outputs, bad input, interruption, determinism."""

import json
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from cosim.cli import main
from cosim.paths import MODELS_DIR, PROJECT_ROOT, SCENARIOS_DIR
from cosim.loop.runner import simulate
from cosim.loop.scenario import load_scenario, with_overrides

SHORT_S = {"square": 2.2, "ramp20": 1.0, "ramp50": 1.0, "sine2": 1.0, "sine5": 1.0,
           "robust": 2.2}


def _short(name, **extra):
    s = load_scenario(SCENARIOS_DIR / f"{name}.toml")
    duration = SHORT_S[name.split("_")[0]]
    return with_overrides(s, {"duration_s": duration, "plant.kind": "lti", **extra})


def _needs_estimator(s):
    if s.estimation.enabled and s.estimation.estimator.startswith("onnx") and not (
            MODELS_DIR / "estimator.onnx").exists():
        pytest.skip("models/estimator.onnx is not shipped yet")


@pytest.mark.parametrize("path", sorted(SCENARIOS_DIR.glob("*.toml")), ids=lambda p: p.stem)
def test_each_shipped_scenario_runs_short_within_sanity_bounds(path):
    s = _short(path.stem)
    _needs_estimator(s)
    result = simulate(s)
    m = result.metrics
    assert result.complete, result.message
    assert m["rmse_um"] < 3.0 and m["max_abs_error_um"] <= 10.0 + 1e-9
    if s.reference.kind == "square":
        assert 0.005 < m["rise_time_s"] < 0.2 and m["overshoot_pct"] < 30.0
    if s.reference.kind == "sine":
        assert -5.0 < m["phase_lag_deg"] < 30.0
    assert m["configuration"] == s.configuration and m["seed"] == s.seed


def test_switching_overshoot_is_below_the_fast_pi_alone():
    cs = simulate(_short("square_cs")).metrics
    fast = simulate(_short("square_pi_f")).metrics
    assert cs["overshoot_pct"] < 0.5 * fast["overshoot_pct"]
    assert cs["rise_time_s"] < simulate(_short("square_pi_m")).metrics["rise_time_s"]


@pytest.mark.parametrize("name", ["sine2_cs", "sine5_cs"])
def test_precompensator_cuts_sinusoidal_rmse(name):
    plain = simulate(_short(name)).metrics
    cpre = simulate(_short(name, **{"precompensator.enabled": True})).metrics
    assert cpre["rmse_um"] < 0.5 * plain["rmse_um"]
    assert abs(cpre["phase_lag_deg"]) < abs(plain["phase_lag_deg"])


def _write(tmp_path, name, text):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


GOOD = 'duration_s = {d}\nseed = 2\n[reference]\nkind = "square"\n[plant]\nkind = "lti"\n'


def test_outputs_columns_and_metrics(tmp_path):
    path = _write(tmp_path, "ok", GOOD.format(d=2.0))
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 0
    folder = tmp_path / "out" / "ok"
    assert sorted(p.name for p in folder.iterdir()) == ["cosim-manifest.json", "metrics.json",
                                                      "plot.png", "timeseries.csv"]
    header = (folder / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert header == ["t_s", "r_um", "r_filtered_um", "y_um", "y_true_um", "v_volt",
                      "controller", "plant_index", "p1_rad_s", "p2_rad_s", "z_rad_s", "k",
                      "est_p1_rad_s", "est_p2_rad_s", "est_z_rad_s", "est_k",
                      "a1_per_s", "a0_per_s2", "est_a1_per_s", "est_a0_per_s2"]
    metrics = json.loads((folder / "metrics.json").read_text())
    for key in ("rise_time_s", "settling_time_s", "overshoot_pct", "rmse_um",
                "max_abs_error_um", "phase_lag_deg", "switch_count", "rejected_estimates",
                "settling_time_from_zero_s", "phase_lag_peak_delay_deg", "seed", "scenario"):
        assert key in metrics
    assert metrics["phase_lag_deg"] is None and metrics["complete"] is True
    assert metrics["steps"] == 2000 and len((folder / "timeseries.csv").read_text().splitlines()) == 2001


def test_bad_input_exits_2_with_one_message_and_writes_nothing(tmp_path, capsys):
    good = _write(tmp_path, "good", GOOD.format(d=1.0))
    bad = _write(tmp_path, "bad", GOOD.format(d=1.0) + "[control]\nhorizon_samples = 2\n")
    out = tmp_path / "out"
    assert main(["run", str(good), str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "control.horizon_samples" in err[0]
    assert not out.exists()
    assert main(["run", str(tmp_path / "missing.toml"), "--out", str(out)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "missing.toml" in line and "no such scenario file" in line
    assert main(["run", str(good), "--duration", "-1", "--out", str(out)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert str(good) in line and "duration_s" in line
    assert not out.exists()


def test_an_out_behind_a_broken_symbolic_link_is_refused_saying_so(tmp_path, capsys):
    """`--out` a dangling link said "cannot create the output folder (File exists)"; a loop of
    links ended in a traceback (RuntimeError: Symlink loop)."""
    good = _write(tmp_path, "good", GOOD.format(d=0.1))
    dangling = tmp_path / "dl"
    dangling.symlink_to(tmp_path / "nowhere")
    loop = tmp_path / "loop1"
    loop.symlink_to(tmp_path / "loop2")
    (tmp_path / "loop2").symlink_to(loop)
    assert main(["run", str(good), "--out", str(dangling)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line == (f"cosim: error: {dangling / 'good'}: cannot be written ({dangling}: a "
                    "symbolic link to a missing target; expected an output folder)")
    assert main(["run", str(good), "--out", str(loop)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line == (f"cosim: error: {loop / 'good'}: {loop} is a loop of symbolic links; "
                    "expected a folder to write into")
    assert not (tmp_path / "nowhere").exists()


def test_diverging_run_is_written_marked_incomplete(tmp_path, capsys):
    path = _write(tmp_path, "div", "divergence_limit_um = 10.2\n" + GOOD.format(d=3.0))
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 1
    assert "diverged" in capsys.readouterr().err
    metrics = json.loads((tmp_path / "out" / "div" / "metrics.json").read_text())
    assert metrics["complete"] is False and "diverged" in metrics["message"]
    assert metrics["steps"] < 3000


def _run_subprocess(args, cwd):
    return subprocess.Popen([sys.executable, "-m", "cosim.cli", "run", *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_same_scenario_and_seed_give_identical_files_across_processes(tmp_path):
    path = _write(tmp_path, "det", GOOD.format(d=1.5).replace('kind = "lti"',
                  'kind = "lti"\nnoise_std_um = 0.002'))
    assert main(["run", str(path), "--out", str(tmp_path / "a")]) == 0
    proc = _run_subprocess([str(path), "--out", str(tmp_path / "b")], PROJECT_ROOT)
    proc.communicate(timeout=120)
    assert proc.returncode == 0
    for name in ("timeseries.csv", "metrics.json"):
        assert (tmp_path / "a" / "det" / name).read_bytes() == \
            (tmp_path / "b" / "det" / name).read_bytes()


def _wait_for_progress(proc, stderr_path, timeout_s: float = 120.0) -> None:
    """Until the run's progress bar reports steps (it is inside the master loop, the SIGTERM
    handler installed): an event, not a guess of how long start-up takes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"run ended early: {stderr_path.read_text(errors='replace')}")
        if "/3000000" in stderr_path.read_text(errors="replace"):
            return
        time.sleep(0.1)
    raise AssertionError("the run never reported progress")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_interrupted_run_leaves_previous_results_and_no_partial_folder(tmp_path, signum):
    path = _write(tmp_path, "long", GOOD.format(d=1.0))
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in (out / "long").iterdir()}
    path.write_text(GOOD.format(d=3000.0))  # long enough to be drawn on a log (every 5 s)
    stderr_path = tmp_path / "stderr.txt"
    with open(stderr_path, "wb") as stderr:
        proc = subprocess.Popen([sys.executable, "-m", "cosim.cli", "run", str(path), "--out",
                                 str(out)], cwd=PROJECT_ROOT, stdout=subprocess.DEVNULL,
                                stderr=stderr)
        try:
            _wait_for_progress(proc, stderr_path)
            proc.send_signal(signum)
            status = proc.wait(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    message = stderr_path.read_text(errors="replace")
    assert status == 130, message  # the CLI's own exit code for an interruption
    assert "cosim: interrupted" in message and "Traceback" not in message, message
    assert sorted(p.name for p in out.iterdir()) == ["long"]
    after = {p.name: p.read_bytes() for p in (out / "long").iterdir()}
    assert after == before


def test_raw_estimates_are_recorded_beside_the_predictors_model(tmp_path):
    """est_* hold every estimate handed to the guard, accepted or not; p1 .. k the accepted."""
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides

    sine = with_overrides(load_scenario(SCENARIOS_DIR / "sine2_me_cs.toml"),
                          {"duration_s": 1.5, "plant.kind": "lti",  # the windowed LS and the
                           "estimation.estimator": "onnx",  # nu-gap guard: every estimate
                           "estimation.guard": "nugap"})  # on a pure sine is refused
    ts = simulate(sine).timeseries
    raw = np.column_stack([ts["est_p1_rad_s"], ts["est_p2_rad_s"], ts["est_z_rad_s"],
                           ts["est_k"]])
    model = np.column_stack([ts["p1_rad_s"], ts["p2_rad_s"], ts["z_rad_s"], ts["k"]])
    first = int(np.argmax(np.isfinite(raw[:, 3])))
    assert first > 0 and np.all(np.isnan(raw[:first]))
    assert np.isfinite(raw[first:, 3]).all()
    # on a pure sine every estimate is rejected: the predictor keeps G0 while raw ones vary
    assert np.all(model == model[0])
    assert np.unique(raw[first:, 3]).size > 1
    nominal_run = simulate(with_overrides(sine, {"estimation.enabled": False})).timeseries
    assert np.isnan(nominal_run["est_k"]).all()


def test_the_timeseries_rebuilds_a_model_in_use_with_complex_poles(tmp_path):
    """On a plant whose poles are complex (a1 x0.6, a0 x1.5: a1^2 < 4 a0) the adopted models'
    poles are nan; k = b1, b0 = -z k and the a1, a0 columns give back every model in use, as
    the CSV is read back, and the raw estimates' the same way."""
    import csv

    from cosim.loop.runner import simulate, write_results
    from cosim.loop.scenario import load_scenario, with_overrides

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_me_cs.toml"), {
        "duration_s": 3.0, "reference.period_s": 1.0, "plant.kind": "lti",
        "plant.switch_period_s": 0.0, "plant.a1_scale": 0.6, "plant.a0_scale": 1.5,
        "name": "complex"})
    result = simulate(scenario)
    write_results(result, tmp_path)
    with open(tmp_path / "complex" / "timeseries.csv", newline="") as stream:
        rows = list(csv.DictReader(stream))
    updates = result.models_in_use[1:]
    assert updates, "the case must adopt an estimate"
    complex_seen = 0
    for start, model in result.models_in_use:
        row = {name: float(value) for name, value in rows[start].items() if name != "controller"}
        if model.a1 ** 2 < 4.0 * model.a0:
            complex_seen += 1
            assert math.isnan(row["p1_rad_s"]) and math.isnan(row["p2_rad_s"])
        b1, b0 = row["k"], -row["z_rad_s"] * row["k"]
        rebuilt = (b1, b0, row["a1_per_s"], row["a0_per_s2"])
        np.testing.assert_allclose(rebuilt, (model.b1, model.b0, model.a1, model.a0),
                                   rtol=1e-11)
    assert complex_seen >= 1
    last = {name: float(value) for name, value in rows[-1].items() if name != "controller"}
    assert math.isfinite(last["est_a1_per_s"]) and math.isfinite(last["est_a0_per_s2"])


def test_a_one_sample_run_writes_its_plot_without_a_warning(tmp_path, capsys):
    """The zoom on the edge spans one sample time when the run has only one (matplotlib warned
    on identical x limits)."""
    import warnings

    path = tmp_path / "one.toml"
    path.write_text('name = "one"\nduration_s = 0.001\n[reference]\nkind = "sine"\n'
                    'frequency_hz = 2.0\namplitude_um = 10.0\n[plant]\nkind = "lti"\n')
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "one" / "plot.png").stat().st_size > 0
    assert "Warning" not in capsys.readouterr().err


def test_a_bare_name_with_its_file_here_says_to_add_toml_and_an_empty_out_is_refused(
        tmp_path, capsys, monkeypatch):
    """`cosim run mine` with mine.toml in the folder: a bare name means a shipped scenario, so
    the message names the file that is here and how to run it, instead of only the shipped
    list.  `--out ""` is refused (it wrote into the working folder)."""
    monkeypatch.chdir(tmp_path)
    _write(tmp_path, "mine", GOOD.format(d=0.1))
    assert main(["run", "mine"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "mine: no such scenario file, nor a shipped scenario; mine.toml is here" in line
    assert "name it mine.toml" in line and "shipped: " not in line
    assert main(["run", "other"]) == 2
    assert "shipped: ramp20_cs" in capsys.readouterr().err
    assert main(["run", "mine.toml", "--out", ""]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line == "cosim: error: cosim run: --out is empty; expected a folder"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.toml"]


def test_an_fmi_version_for_a_run_that_builds_no_fmu_is_refused(tmp_path, capsys):
    """`cosim run --plant lti --fmi-version 3` built no FMU and ran as without the option (exit
    0): the user believed the run was on FMI 3.0.  Refused, before any run, naming the option;
    it still applies wherever the run builds an FMU (the plant FMU or, with --controller fmu,
    the controller FMU)."""
    out = tmp_path / "out"
    for version in ("2", "3"):
        assert main(["run", "square_cs", "--plant", "lti", "--duration", "0.01",
                     "--fmi-version", version, "--out", str(out)]) == 2
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert line.startswith(f"cosim: error: --fmi-version {version}: this run builds no FMU")
        assert "--plant fmu" in line and "--controller fmu" in line
    assert not out.exists()
    assert main(["run", "square_cs", "--plant", "lti", "--duration", "0.01", "--out",
                 str(out)]) == 0
    assert main(["run", "square_cs", "--plant", "lti", "--duration", "0.01",
                 "--fmi-version", "3", "--controller", "fmu", "--out", str(tmp_path / "c")]) == 0
    capsys.readouterr()


def test_cosim_run_notes_a_reference_table_in_ms_and_a_range_that_saturates(tmp_path, capsys,
                                                                           monkeypatch):
    """Two valid scenarios that are likely slips ran without a word: a CSV reference whose
    times are in ms (the run follows 0.2 % of it) and an amplifier range typed in mV (v sits
    at the limit most of the run).  Each now gets a note naming the key and the figure; a
    shipped scenario gets none, and the results are the same files either way."""
    from cosim.loop.notes import run_notes

    monkeypatch.chdir(tmp_path)
    (tmp_path / "ms.csv").write_text("0,0\n1000,5\n")
    (tmp_path / "table.toml").write_text(
        'duration_s = 2.0\n[reference]\nkind = "csv"\npath = "ms.csv"\n'
        '[plant]\nkind = "lti"\n')
    (tmp_path / "narrow.toml").write_text(
        'duration_s = 1.0\n[reference]\nkind = "sine"\nfrequency_hz = 2.0\namplitude_um = 10.0\n'
        '[plant]\nkind = "lti"\nv_min_volt = -0.15\nv_max_volt = 0.15\n')
    assert main(["run", "table.toml", "narrow.toml", "--out", "r"]) == 0
    err = capsys.readouterr().err
    assert ("cosim: note: table: reference.path = 'ms.csv': its times run to 1000 s and the "
            "run lasts 2 s, so it followed the first 0.2 % of the table") in err
    assert "cosim: note: narrow: v sat at the amplifier's limit in " in err
    assert "(plant.v_min_volt .. v_max_volt = -0.15 .. 0.15 V)" in err
    assert sorted(p.name for p in (tmp_path / "r" / "table").iterdir()) == [
        "cosim-manifest.json", "metrics.json", "plot.png", "timeseries.csv"]
    assert main(["run", "square_cs", "--plant", "lti", "--duration", "1", "--out", "r"]) == 0
    assert "note" not in capsys.readouterr().err
    wide = simulate(load_scenario(tmp_path / "narrow.toml"))
    assert run_notes(wide)  # the figures behind it: at the limit in most samples
    share = np.mean(np.abs(np.abs(wide.timeseries["v_volt"]) - 0.15) < 1e-9)
    assert share > 0.5
    relaxed = simulate(with_overrides(load_scenario(tmp_path / "narrow.toml"),
                                      {"plant.v_min_volt": -150.0, "plant.v_max_volt": 150.0}))
    assert run_notes(relaxed) == []


def test_a_cpre_frequency_2_pi_times_the_sines_is_noted():
    """precompensator.frequency_hz = 12.566 on a 2 Hz sine (rad/s typed for Hz) ran with no
    word, RMSE 2.33 um against 0.04 um; a design frequency of another tone is not a slip."""
    from cosim.loop.notes import precompensator_frequency_note

    base = load_scenario(SCENARIOS_DIR / "sine2_me_cs_cpre.toml")
    assert base.reference.frequency_hz == 2.0
    for frequency_hz, noted in ((4 * math.pi, True), (1 / math.pi, True), (2.0, False),
                                (5.0, False), (4 * math.pi * 1.02, False)):
        scenario = with_overrides(base, {"precompensator.frequency_hz": frequency_hz})
        note = precompensator_frequency_note(scenario)
        assert (note is not None) == noted, frequency_hz
        if noted:
            assert note.startswith(f"precompensator.frequency_hz = {frequency_hz:g} is ")
    assert precompensator_frequency_note(base) is None  # the sine's own frequency, by default
    off = with_overrides(base, {"precompensator.enabled": False})
    assert precompensator_frequency_note(off) is None


def test_a_sweep_or_a_suite_file_given_as_a_scenario_says_what_it_is(tmp_path, capsys):
    """`cosim run` (and `cosim new sweep --base`) on a sweep file or the drift suite file
    listed its keys as unknown scenario keys; it now says which kind of file it is and which
    command runs it."""
    from cosim.paths import SCENARIOS_DIR as SHIPPED

    sweep_file = SHIPPED / "sweeps" / "robustness.toml"
    suite_file = SHIPPED / "drift" / "suite.toml"
    assert main(["run", str(sweep_file), "--out", str(tmp_path / "r")]) == 2
    assert f"a sweep file (it has 'base'), not a scenario (run it with: cosim sweep {sweep_file})" \
        in capsys.readouterr().err
    assert main(["run", str(suite_file), "--out", str(tmp_path / "r")]) == 2
    assert "a drift suite file" in capsys.readouterr().err
    assert main(["new", "sweep", "s", "--base", str(sweep_file), "--out", str(tmp_path)]) == 2
    assert "a sweep file (it has 'base')" in capsys.readouterr().err
    assert not (tmp_path / "r").exists() and not (tmp_path / "s.toml").exists()


def test_a_run_whose_estimation_adopted_nothing_is_noted(tmp_path):
    """The windowed LS estimator on a pure sine under the default physical guard has every
    estimate refused: the run is C.S., and its summary line looked like any other M.E. run.
    The note says so with the refusals' reasons; a run that adopted a model has no note."""
    from cosim.loop.notes import estimation_note

    path = tmp_path / "lsine.toml"
    path.write_text('duration_s = 1.5\n[reference]\nkind = "sine"\nfrequency_hz = 2.0\n'
                    'amplitude_um = 10.0\n[plant]\nkind = "lti"\n[estimation]\nenabled = true\n'
                    'estimator = "onnx"\n')
    run = simulate(load_scenario(path))
    assert run.metrics["model_updates"] == 0 and run.metrics["rejected_estimates"] > 0
    note = estimation_note(run)
    assert note.startswith("model estimation (onnx, guard physical) adopted none of its "
                           f"estimates ({run.metrics['rejected_estimates']} refused: ")
    assert "so the run was C.S. with G0" in note
    oracle = simulate(with_overrides(load_scenario(path), {
        "estimation.estimator": "oracle", "plant.b1_scale": 1.5, "plant.b0_scale": 1.5}))
    assert oracle.metrics["model_updates"] > 0 and estimation_note(oracle) is None
    off = simulate(with_overrides(load_scenario(path), {"estimation.enabled": False}))
    assert estimation_note(off) is None


def test_the_note_of_refusals_without_reasons_names_none():
    """The nu-gap guard and the controller FMU count refusals without reasons (``refusals``
    null): the note gives the count alone, not an empty list after a colon."""
    from types import SimpleNamespace

    from cosim.loop.notes import estimation_note

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "sine2_me_cs.toml"),
                              {"estimation.guard": "nugap"})
    run = SimpleNamespace(scenario=scenario, metrics={"model_updates": 0,
                                                      "rejected_estimates": 72, "refusals": None})
    assert "(72 refused), so the run was C.S. with G0;" in estimation_note(run)
