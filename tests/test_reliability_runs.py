"""Reliability of runs and their results (issue 7, items 5 and 6).

- results are written to a temporary folder and renamed into place; a failure or an interrupt
  while writing leaves the previous results untouched and no partial folder;
- a ``cosim run`` process interrupted with SIGINT or SIGTERM leaves the previous results
  untouched and no partial folder;
- a run that diverges stops with a clear message and keeps its recorded data marked incomplete;
- the same scenario and seed give byte-identical timeseries.csv and metrics.json in two
  separate processes.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cosim.errors import UserError
from cosim.loop import runner
from cosim.files import MANIFEST_NAME, SCRATCH_MARKER_NAME, clean_stale_folders, write_manifest
from cosim.loop.scenario import load_scenario
from hostile import writers_leftover

COSIM = [sys.executable, "-m", "cosim.cli"]


def write_scenario(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (relative path -> bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


SWITCHING = """
name = "{name}"
duration_s = {duration}
seed = {seed}
[reference]
kind = "square"
[plant]
kind = "{plant}"
switch_period_s = 0.5
noise_std_um = {noise}
[control]
mode = "switching"
[estimation]
enabled = {estimation}
estimator = "{estimator}"
[outputs]
plot = {plot}
"""


def switching_scenario(tmp_path: Path, name="loop", duration=1.0, seed=1, plant="lti",
                       noise=0.0, estimation="false", estimator="rls", plot="false") -> Path:
    return write_scenario(tmp_path / f"{name}.toml", SWITCHING.format(
        name=name, duration=duration, seed=seed, plant=plant, noise=noise,
        estimation=estimation, estimator=estimator, plot=plot))


# --------------------------------------------------------------------------------------------
# Atomic write


def test_results_are_written_in_a_temporary_folder_and_renamed_into_place(tmp_path,
                                                                         monkeypatch):
    import cosim.loop.plots

    scenario = load_scenario(switching_scenario(tmp_path, plot="true", duration=0.3))
    out = tmp_path / "out"
    runner.write_results(runner.simulate(scenario), out)
    old = snapshot(out / "loop")
    assert set(old) == {"timeseries.csv", "metrics.json", "plot.png", MANIFEST_NAME}
    seen = {}
    real_plot = cosim.loop.plots.plot_run

    def observing_plot(result, path):
        # the last file is being written: the target still holds the previous results only
        seen["folder"] = Path(path).parent
        seen["target_then"] = snapshot(out / "loop")
        seen["temp_then"] = sorted(p.name for p in Path(path).parent.iterdir())
        real_plot(result, path)

    monkeypatch.setattr(cosim.loop.plots, "plot_run", observing_plot)
    second = runner.simulate(load_scenario(switching_scenario(tmp_path, plot="true",
                                                              duration=0.4)))
    runner.write_results(second, out)
    assert seen["folder"] != out / "loop" and seen["folder"].parent == out
    assert seen["target_then"] == old
    # with the marker that makes it the toolchain's should the writer be killed now
    assert seen["temp_then"] == [SCRATCH_MARKER_NAME, "metrics.json", "timeseries.csv"]
    assert not seen["folder"].exists()
    assert sorted(p.name for p in out.iterdir()) == ["loop"]
    new = snapshot(out / "loop")
    assert new != old and json.loads(new["metrics.json"])["steps"] == 400


@pytest.mark.parametrize("fault", ["KeyboardInterrupt", "OSError", "nan-in-metrics"])
def test_a_failure_while_writing_keeps_the_previous_results(tmp_path, monkeypatch, fault):
    import cosim.loop.plots

    out = tmp_path / "out"
    first = runner.simulate(load_scenario(switching_scenario(tmp_path, plot="true",
                                                             duration=0.3)))
    runner.write_results(first, out)
    old = snapshot(out / "loop")
    result = runner.simulate(load_scenario(switching_scenario(tmp_path, plot="true",
                                                              duration=0.5)))
    if fault == "nan-in-metrics":  # metrics.json refuses NaN (allow_nan=False)
        result.metrics["rmse_um"] = math.nan
        expected = ValueError
    else:
        expected = KeyboardInterrupt if fault == "KeyboardInterrupt" else OSError

        def failing_plot(result, path):
            Path(path).write_bytes(b"half a png")
            raise expected("disk gone" if expected is OSError else None)

        monkeypatch.setattr(cosim.loop.plots, "plot_run", failing_plot)
    if expected is OSError:  # a failed write is the user's disk: one message naming the path
        expected = UserError
    with pytest.raises(expected):
        runner.write_results(result, out)
    assert sorted(p.name for p in out.iterdir()) == ["loop"]  # no partial or old folder
    assert snapshot(out / "loop") == old


# --------------------------------------------------------------------------------------------
# Interrupted runs


def _wait_until_running(proc, stderr_path: Path, timeout_s: float = 90.0) -> None:
    """Until the progress bar shows steps being done (the run is inside the master loop)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"run ended early: {stderr_path.read_text()}")
        text = stderr_path.read_text(errors="replace")
        if "step" in text and "/3000000" in text:
            return
        time.sleep(0.1)
    raise AssertionError("the run never reported progress")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_run_keeps_previous_results_and_leaves_no_partial_folder(tmp_path,
                                                                            signum):
    # long enough for the bar to be drawn on a log (every 5 s)
    path = switching_scenario(tmp_path, name="long", duration=3000.0, plot="true")
    out = tmp_path / "out"
    first = subprocess.run(COSIM + ["run", str(path), "--out", str(out), "--duration", "0.2"],
                           capture_output=True, text=True, timeout=120)
    assert first.returncode == 0, first.stderr
    old = snapshot(out)
    assert set(old) == {"long/timeseries.csv", "long/metrics.json", "long/plot.png",
                        f"long/{MANIFEST_NAME}"}
    stderr_path = tmp_path / "stderr.txt"
    with open(stderr_path, "wb") as stderr:
        proc = subprocess.Popen(COSIM + ["run", str(path), "--out", str(out)],
                                stdout=subprocess.DEVNULL, stderr=stderr)
        try:
            _wait_until_running(proc, stderr_path)
            proc.send_signal(signum)
            status = proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    message = stderr_path.read_text(errors="replace")
    assert status == 130, message
    assert "interrupted" in message and "Traceback" not in message
    assert sorted(p.name for p in out.iterdir()) == ["long"]  # no partial folder
    assert snapshot(out) == old  # previous results untouched


#: A process that formats a run's timeseries.csv over and over, as ``cosim run`` does once a
#: run (seconds for a long one), with SIGTERM raising KeyboardInterrupt as in the CLI.
_FORMATTING = """
import signal, sys, time
import numpy as np
from cosim.cli import _raise_terminated
from cosim.loop.runner import TIMESERIES_COLUMNS, timeseries_csv_text
signal.signal(signal.SIGTERM, _raise_terminated)
n = 20000
series = {name: np.zeros(n, dtype=np.int64) if name in ("controller", "plant_index")
          else np.linspace(0.0, 1.0, n) for name in TIMESERIES_COLUMNS}
timeseries_csv_text(series)
print("ready", flush=True)
try:
    end = time.monotonic() + 10.0
    while time.monotonic() < end:
        timeseries_csv_text(series)
    print("not interrupted", flush=True)
except KeyboardInterrupt:
    print("interrupted", flush=True)
"""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_an_interrupt_while_timeseries_csv_is_formatted_is_not_lost(signum):
    """np.char.mod, which formatted the columns, swallowed a Ctrl-C or SIGTERM from another
    process that arrived while it ran (most of the formatting's time): the run went on,
    exited 0 and replaced the previous results.  Three tries, each at another moment."""
    for attempt in range(3):
        proc = subprocess.Popen([sys.executable, "-c", _FORMATTING], stdout=subprocess.PIPE,
                                text=True)
        try:
            assert proc.stdout.readline().strip() == "ready"
            time.sleep(0.3 + 0.2 * attempt)
            proc.send_signal(signum)
            out, _ = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert out.strip() == "interrupted", f"attempt {attempt}: {out.strip()}"


# --------------------------------------------------------------------------------------------
# Divergence

DIVERGING = """
# legitimate through the schema: the plant gain drifts by -10 %/s, so it changes sign at
# t = 10 s and the PI loop turns into positive feedback
name = "diverge"
duration_s = 20.0
seed = 3
[reference]
kind = "step"
final_um = 10.0
[plant]
kind = "{plant}"
switch_period_s = 0.0
gain_drift_per_s = -0.1
[control]
mode = "fixed"
fixed_controller = "f"
[outputs]
plot = {plot}
"""


@pytest.mark.parametrize("plant", ["lti", "fmu"])
def test_diverging_run_stops_with_a_clear_message_and_keeps_data_marked_incomplete(tmp_path,
                                                                                  plant):
    path = write_scenario(tmp_path / "diverge.toml",
                          DIVERGING.format(plant=plant, plot="true"))
    out = tmp_path / "out"
    result = subprocess.run(COSIM + ["run", str(path), "--out", str(out)], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 1, result.stderr  # not a success, not a usage error
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert "diverged" in lines[0] and "incomplete" in lines[0] and "diverge" in lines[0]
    folder = out / "diverge"
    assert sorted(p.name for p in folder.iterdir()) == sorted(["metrics.json", "plot.png",
                                                               "timeseries.csv", MANIFEST_NAME])
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["complete"] is False
    assert "diverged" in metrics["message"]
    with open(folder / "timeseries.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == metrics["steps"] < 20000  # stopped early ...
    assert float(rows[-1]["t_s"]) > 10.0  # ... after the gain changed sign
    y = [float(r["y_um"]) for r in rows]
    assert all(math.isfinite(v) for v in y)
    assert abs(y[-1]) > 200.0 and all(abs(v) <= 200.0 for v in y[:-1])  # the limit, recorded
    assert abs(y[9000] - 10.0) < 0.5  # the data before divergence is the real, settled run


def test_divergence_limit_from_the_scenario_is_the_one_applied(tmp_path):
    """A scenario may set a tighter divergence_limit_um; y overshooting it stops the run."""
    text = DIVERGING.format(plant="lti", plot="false").replace(
        'name = "diverge"', 'name = "tight"\ndivergence_limit_um = 5.0')
    scenario = load_scenario(write_scenario(tmp_path / "tight.toml", text))
    result = runner.simulate(scenario)
    assert not result.complete and "limit |y| <= 5 um" in result.message
    assert result.metrics["complete"] is False and result.metrics["steps"] < 1000
    y = result.timeseries["y_um"]
    assert abs(y[-1]) > 5.0 and all(abs(y[:-1]) <= 5.0)


# --------------------------------------------------------------------------------------------
# Determinism


@pytest.mark.parametrize("case", [
    dict(plant="fmu", noise=0.01, estimation="false"),
    dict(plant="lti", noise=0.002, estimation="true", estimator="rls"),
    dict(plant="fmu", noise=0.002, estimation="true", estimator="iv"),
], ids=["fmu-noise-cs", "lti-noise-me-rls", "fmu-noise-me-iv"])
def test_same_scenario_and_seed_give_byte_identical_results_across_processes(tmp_path, case):
    path = switching_scenario(tmp_path, duration=2.0, seed=7, **case)
    outputs = []
    for hash_seed in ("1", "2"):
        out = tmp_path / f"out{hash_seed}"
        result = subprocess.run(COSIM + ["run", str(path), "--out", str(out)],
                                capture_output=True, text=True, timeout=300,
                                env=dict(os.environ, PYTHONHASHSEED=hash_seed))
        assert result.returncode == 0, result.stderr
        outputs.append(snapshot(out / "loop"))
    first, second = outputs
    assert set(first) == {"timeseries.csv", "metrics.json", MANIFEST_NAME}
    assert first["timeseries.csv"] == second["timeseries.csv"]
    assert first["metrics.json"] == second["metrics.json"]
    # and the run is not trivially constant: noise and switching are in the data
    metrics = json.loads(first["metrics.json"])
    assert metrics["switch_count"] > 0 and metrics["seed"] == 7
    with_other_seed = subprocess.run(
        COSIM + ["run", str(switching_scenario(tmp_path, name="other", duration=2.0, seed=8,
                                               **case)), "--out", str(tmp_path / "o")],
        capture_output=True, text=True, timeout=300)
    assert with_other_seed.returncode == 0, with_other_seed.stderr
    assert (tmp_path / "o" / "other" / "timeseries.csv").read_bytes() != \
        first["timeseries.csv"]


SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"


@pytest.mark.parametrize("name", ["square_me_cs", "robust_sine2_me_cs_cpre"])
def test_shipped_me_scenarios_are_byte_identical_across_processes(tmp_path, name):
    """The study's M.E. + C.S. (the default estimator, plant FMU), and the robust case with noise,
    hysteresis and Cpre: the same bytes from two processes."""
    outputs = []
    for hash_seed in ("3", "4"):
        out = tmp_path / f"out{hash_seed}"
        result = subprocess.run(
            COSIM + ["run", str(SCENARIO_DIR / f"{name}.toml"), "--out", str(out),
                     "--duration", "2.0"],
            capture_output=True, text=True, timeout=300,
            env=dict(os.environ, PYTHONHASHSEED=hash_seed))
        assert result.returncode == 0, result.stderr
        outputs.append(snapshot(out / name))
    first, second = outputs
    assert first["timeseries.csv"] == second["timeseries.csv"]
    assert first["metrics.json"] == second["metrics.json"]
    # the estimator was at work: its raw estimates are recorded (the guard may have found no
    # evidence for a change on the study's plants, 3 % from G0: no update is then no refusal)
    rows = list(csv.DictReader(first["timeseries.csv"].decode().splitlines()))
    assert sum(row["est_k"] != "nan" for row in rows) > 1000


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_leftovers_of_a_killed_run_are_cleaned_or_restored(tmp_path):
    """SIGKILL cannot be handled: the next run removes a dead run's partial folder and puts back
    a results folder that a kill between the two renames left aside."""
    scenario = load_scenario(switching_scenario(tmp_path, duration=0.2))
    result = runner.simulate(scenario)
    out = tmp_path / "out"
    out.mkdir()
    dead = _dead_pid()
    # the writers' form, <pid>-<8 hex digits>, and what they leave: the partial folder's marker
    partial = writers_leftover(out / f".loop.partial-{dead}-0123abcd", "half")
    aside = out / f".loop.old-{dead}-4567cdef"
    aside.mkdir()
    (aside / "metrics.json").write_text("{}")
    write_manifest(aside)  # an old folder is always one the toolchain wrote
    clean_stale_folders(out, "loop")
    assert not partial.exists()
    assert (out / "loop" / "metrics.json").read_text() == "{}"  # restored, not lost
    assert not aside.exists()
    writers_leftover(out / f".loop.old-{dead}-89abcdef")
    runner.write_results(result, out)
    assert sorted(p.name for p in out.iterdir()) == ["loop"]
    assert json.loads((out / "loop" / "metrics.json").read_text())["steps"] == 200


def test_a_live_runs_temporary_folder_is_left_alone(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    live = out / f".loop.partial-{os.getppid()}-0123abcd"
    live.mkdir()
    clean_stale_folders(out, "loop")
    assert live.exists()
