"""Real sweeps through the runner: local vs Dask, interruption and resume, failing cases."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cosim import sweep
from cosim.cli import main

BASE = """
duration_s = {duration}
[reference]
kind = "square"
period_s = {duration}
first_rise_s = {rise}
[plant]
switch_period_s = 0.1
[outputs]
plot = false
"""

SMALL_SWEEP = """
base = "base.toml"
seed = 17
count = 3
[random]
"plant.switch_seed" = {integers = [0, 1000]}
"plant.noise_std_um" = {uniform = [0.0, 0.005]}
[configurations.fixed_m]
"control.mode" = "fixed"
"control.fixed_controller" = "m"
[configurations."C.S."]
"control.mode" = "switching"
"""


def write(folder: Path, sweep_text: str, duration: float = 0.3) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "base.toml").write_text(BASE.format(duration=duration, rise=duration / 4))
    path = folder / "study.toml"
    path.write_text(sweep_text)
    return path


def records(out: Path) -> dict:
    return {p.stem: json.loads(p.read_text()) for p in (out / "cases").glob("*.json")}


def test_local_and_dask_give_identical_tables_equal_to_direct_runs(tmp_path, capsys):
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import parse_scenario

    path = write(tmp_path, SMALL_SWEEP)
    local, dask = tmp_path / "local", tmp_path / "dask"
    assert main(["sweep", str(path), "--out", str(local), "--workers", "2", "--no-progress"]) == 0
    assert main(["sweep", str(path), "--out", str(dask), "--dask", "local:2", "--no-progress"]) == 0
    capsys.readouterr()
    assert (local / "cases.csv").read_bytes() == (dask / "cases.csv").read_bytes()
    assert (local / "summary.json").read_bytes() == (dask / "summary.json").read_bytes()
    summary = json.loads((local / "summary.json").read_text())
    assert summary["n_cases"] == 6 and summary["n_ok"] == 6
    assert set(summary["configurations"]) == {"fixed_m", "C.S."}
    # Each stored result equals a direct, in-process run of the same resolved scenario.
    cases = sweep.resolve_cases(sweep.load_sweep(path))
    stored = records(local)
    for case in cases[::2]:
        direct = simulate(parse_scenario(case.scenario_doc, "direct"), progress=False)
        assert stored[case.case_hash]["metrics"]["rmse_um"] == direct.metrics["rmse_um"]
        assert stored[case.case_hash]["metrics"]["max_abs_error_um"] == \
            direct.metrics["max_abs_error_um"]
    # Common random numbers: the two configurations see the same draws, in the same order.
    draws = [c.parameters for c in cases]
    assert draws[:3] == draws[3:]


@pytest.mark.slow
def test_resume_after_interrupt_runs_only_the_missing_cases(tmp_path, capsys):
    count = 14
    path = write(tmp_path, SMALL_SWEEP.replace("count = 3", f"count = {count}")
                 .split("[configurations")[0], duration=1.0)
    out = tmp_path / "out"
    command = [sys.executable, "-m", "cosim.cli", "sweep", str(path), "--out", str(out),
               "--workers", "1", "--no-progress"]
    # the child must run the code under test (this checkout), not whichever cosim is installed
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(Path(sweep.__file__).resolve().parents[2])]
        + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               start_new_session=True, cwd=tmp_path, env=env)
    try:
        deadline = time.monotonic() + 240
        while len(list((out / "cases").glob("*.json"))) < 2 and time.monotonic() < deadline:
            assert process.poll() is None, process.communicate()
            time.sleep(0.05)
        seen = len(list((out / "cases").glob("*.json")))
        # Ctrl-C to the whole group (the parent and its worker, as a terminal does); the parent
        # takes it at its next look (no lock held), so at most the outcome in hand is stored
        os.killpg(process.pid, signal.SIGINT)
        _, err = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    assert process.returncode == 130, err
    assert b"sweep interrupted" in err and b"Traceback" not in err, err
    before = records(out)
    assert 2 <= seen <= len(before) <= seen + 1 < count
    assert not (out / "cases.csv").exists()  # no table from a half-done sweep

    assert main(["sweep", str(path), "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    assert f"{len(before)} already done, {count - len(before)} run" in capsys.readouterr().err
    after = records(out)
    assert len(after) == count
    for key, record in before.items():  # finished cases were not run again
        assert after[key]["execution"] == record["execution"]
    new_runs = {r["execution"]["id"] for k, r in after.items() if k not in before}
    assert len(new_runs) == count - len(before)
    assert all(r["status"] == "ok" for r in after.values())


def truncated_binary_fmu(tmp_path):
    """The plant FMU with another GUID in its model description: it passes the gate (a valid
    archive, a library exporting every FMI function) and its fmi2Instantiate refuses it."""
    import re
    import zipfile

    from cosim.fmu.build import build_plant_fmu

    good = build_plant_fmu(tmp_path / "good_fmu")
    broken = tmp_path / "wrong_guid.fmu"
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(broken, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                data = re.sub(rb'guid="\{[0-9a-f-]+\}"',
                              b'guid="{00000000-0000-0000-0000-000000000000}"', data)
            dst.writestr(item, data)
    return broken


def test_failing_cases_are_recorded_and_redone_on_resume(tmp_path, capsys):
    text = """
base = "base.toml"
[grid]
"divergence_limit_um" = [200.0, 1.0]
"""
    path = write(tmp_path, text)
    out = tmp_path / "out"
    # a failed (diverged) case makes the exit status 1
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--no-progress"]) == 1
    rows = (out / "cases.csv").read_text().splitlines()
    assert len(rows) == 3
    first = records(out)
    statuses = sorted(r["status"] for r in first.values())
    assert statuses == ["diverged", "ok"]
    diverged = next(r for r in first.values() if r["status"] == "diverged")
    assert diverged["error"] and diverged["error"] in rows[2]
    # Raising inside the runner: a plant FMU that passes the gate (a well-formed archive whose
    # binary starts with a valid ELF header) but whose library is truncated, so loading fails.
    broken = truncated_binary_fmu(tmp_path)
    fmu_path = write(tmp_path / "fmu", f"""
base = "base.toml"
plant = "fmu"
[grid]
"plant.fmu_path" = ["{broken}"]
""")
    fmu_out = tmp_path / "fmu_out"
    assert main(["sweep", str(fmu_path), "--out", str(fmu_out), "--workers", "1",
                 "--no-progress"]) == 1
    (failed,) = records(fmu_out).values()
    assert failed["status"] == "error" and failed["error"]
    summary = json.loads((fmu_out / "summary.json").read_text())
    assert summary["n_failed"] == 1 and summary["n_ok"] == 0
    # Resume redoes the failed case only.
    capsys.readouterr()
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--no-progress"]) == 1
    assert "1 already done, 1 run" in capsys.readouterr().err
    second = records(out)
    for key, record in first.items():
        same = second[key]["execution"] == record["execution"]
        assert same == (record["status"] == "ok")


SWEEPS_DOC_HEADER = "| configuration | n ok | RMSE µm | overshoot % | settling s | rise s |"
SWEEPS_DOC_METRICS = ("rmse_um", "overshoot_pct", "settling_time_s", "rise_time_s")
SWEEPS_DOC_CONFIGURATIONS = {"PI m (fixed)": "PI m", "C.S.": "C.S.", "M.E. + C.S.": "M.E. + C.S."}


@pytest.mark.slow
def test_the_robustness_table_of_the_docs_is_what_the_shipped_sweep_gives(tmp_path, capsys):
    """docs/sweeps.md's robustness table (``cosim sweep scenarios/sweeps/robustness.toml``):
    every cell, mean / p95 / worst, held to the sweep's summary.json at the precision shown."""
    from cosim.paths import SCENARIOS_DIR
    from doc_tables import DOCS_DIR, number_matches, table_rows

    out = tmp_path / "robustness"
    assert main(["sweep", str(SCENARIOS_DIR / "sweeps" / "robustness.toml"), "--out", str(out),
                 "--workers", "2"]) == 0
    capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())["configurations"]
    rows = table_rows(DOCS_DIR / "sweeps.md", SWEEPS_DOC_HEADER)
    assert [row[0] for row in rows] == list(SWEEPS_DOC_CONFIGURATIONS)
    wrong = []
    for label, n_ok, *cells in rows:
        configuration = summary[SWEEPS_DOC_CONFIGURATIONS[label]]
        assert int(n_ok) == configuration["n_ok"] == 30
        for key, cell in zip(SWEEPS_DOC_METRICS, cells, strict=True):
            figures = configuration["metrics"][key]
            for statistic, text in zip(("mean", "p95", "worst"), cell.split(" / "), strict=True):
                if not number_matches(figures[statistic], text):
                    wrong.append(f"{label} {key} {statistic}: the doc says {text}, the sweep "
                                 f"gives {figures[statistic]:.6g}")
    assert not wrong, "\n".join(wrong)


CSV_BASE = """
duration_s = 0.2
[reference]
kind = "csv"
path = "r.csv"
[plant]
kind = "lti"
[outputs]
plot = false
"""


def test_a_resumed_sweep_runs_again_the_cases_whose_reference_file_changed(tmp_path, capsys):
    """A case is keyed by its scenario and by the contents of the files it names: after the
    CSV reference is edited, a re-run into the same folder runs the cases again instead of
    reusing their records; an unchanged file is reused."""
    (tmp_path / "base.toml").write_text(CSV_BASE)
    (tmp_path / "r.csv").write_text("t_s,r_um\n0.0,0.0\n0.05,5.0\n0.2,5.0\n")
    path = tmp_path / "study.toml"
    path.write_text('base = "base.toml"\n[grid]\n"plant.switch_seed" = [1, 2]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    first = records(out)
    assert len(first) == 2
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    assert "2 already done, 0 run" in capsys.readouterr().err
    (tmp_path / "r.csv").write_text("t_s,r_um\n0.0,0.0\n0.05,8.0\n0.2,8.0\n")
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    assert "0 already done, 2 run" in capsys.readouterr().err
    second = {key: record for key, record in records(out).items() if key not in first}
    assert len(second) == 2
    assert all(record["status"] == "ok" for record in second.values())
