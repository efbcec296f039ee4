"""Negative controls of the gates: each gate shown to refuse a real defect, not only to pass.

- fmpy validation of a built FMU (``validate_fmu``): an FMU whose model description breaks the
  schema is refused, naming the problem; the same FMU intact passes;
- the ONNX parity check of ``cosim export onnx``: a graph built wrong (a wrong sample time in
  the LS stage, the trees of two targets swapped) fails parity, exit 2, nothing written;
- the FMU build cache of a test run lives in the session's temporary folder.

(The FMU gate's trap library is compiled for real or its tests fail: tests/test_fmu_import.py.)
"""

from __future__ import annotations

import json
import re
import zipfile
from pathlib import Path

import pytest

from cosim.cli import main
from cosim.errors import UserError
from cosim.files import MANIFEST_NAME
from cosim.paths import BUILD_DIR_ENV, MODELS_DIR, PROJECT_ROOT, build_root


# --------------------------------------------------------------------------------------------
# fmpy validation


def _rewrite_description(fmu: Path, out: Path, edit) -> Path:
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                data = edit(data)
            dst.writestr(item, data)
    return out


def test_fmpy_validation_refuses_a_schema_invalid_fmu_and_passes_the_intact_one(tmp_path):
    from cosim.fmu.build import ensure_plant_fmu, validate_fmu

    fmu = ensure_plant_fmu()
    validate_fmu(fmu)  # the control of the control: the intact FMU passes
    intact = _rewrite_description(fmu, tmp_path / "intact.fmu", lambda xml: xml)
    validate_fmu(intact)

    def without_guid(xml: bytes) -> bytes:
        text = xml.decode()
        start = text.index(' guid="')
        end = text.index('"', start + len(' guid="'))
        return (text[:start] + text[end + 1:]).encode()

    broken = _rewrite_description(fmu, tmp_path / "no_guid.fmu", without_guid)
    with pytest.raises(UserError, match="fmpy validation failed") as refused:
        validate_fmu(broken)
    assert "guid" in str(refused.value)

    def output_not_in_structure(xml: bytes) -> bytes:  # schema-valid, semantically wrong
        text = xml.decode()
        start = text.index("<Outputs>")
        end = text.index("</Outputs>") + len("</Outputs>")
        return (text[:start] + text[end:]).encode()

    unlisted = _rewrite_description(fmu, tmp_path / "unlisted.fmu", output_not_in_structure)
    with pytest.raises(UserError, match="fmpy validation failed"):
        validate_fmu(unlisted)


# --------------------------------------------------------------------------------------------
# ONNX parity


def _refused_export(tmp_path, capsys, models_dir=MODELS_DIR, windows="200") -> str:
    """Run ``cosim export onnx`` into an empty folder; it must exit 2 with no traceback and
    write nothing.  Returns what it printed on stderr."""
    out = tmp_path / "out"
    out.mkdir()
    code = main(["export", "onnx", "--models", str(models_dir), "--out", str(out),
                 "--windows", windows])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err and list(out.iterdir()) == []
    return err


def _wrong_sample_time(builder):
    def build(window_length, sample_time_s, *args, **kwargs):
        return builder(window_length, sample_time_s * 1.01, *args, **kwargs)
    return build


def _swapped_targets(builder):
    def build(window_length, sample_time_s, tree_models, *args, **kwargs):
        swapped = [tree_models[1], tree_models[0], *tree_models[2:]]
        return builder(window_length, sample_time_s, swapped, *args, **kwargs)
    return build


@pytest.mark.parametrize("builder, wrong, failing", [
    ("build_ls_graph", _wrong_sample_time, "LS"),
    ("build_hybrid_graph", _wrong_sample_time, "hybrid"),
    ("build_paper_graph", _swapped_targets, "paper"),
])
def test_a_wrong_onnx_graph_fails_parity_and_nothing_is_written(tmp_path, monkeypatch, capsys,
                                                                 builder, wrong, failing):
    from cosim.estimators import graphs

    monkeypatch.setattr(graphs, builder, wrong(getattr(graphs, builder)))
    err = _refused_export(tmp_path, capsys)
    limit = {"LS": "0.0001", "hybrid": "0.0001", "paper": "2e-06"}[failing]
    # only the wrong graph is named, with its error and its limit
    assert re.search(rf"{re.escape(str(MODELS_DIR))}: ONNX parity check failed \(relative "
                     rf"error\): {failing} [0-9.]+(e[-+]\d+)? > {limit}$",
                     err, re.MULTILINE), err


@pytest.mark.parametrize("paper_from, hybrid_from", [
    ("estimator_hybrid_xgb.json", "estimator_paper_xgb.json"),  # the two swapped
    ("estimator_paper_xgb.json", "estimator_paper_xgb.json"),  # the study's in both places
    ("estimator_hybrid_xgb.json", "estimator_hybrid_xgb.json"),  # the hybrid in both places
])
def test_bundles_of_the_wrong_kind_are_refused_before_any_graph_is_built(tmp_path, capsys,
                                                                         paper_from,
                                                                         hybrid_from):
    """A bundle of the other kind in either place (or both): refused by name, nothing
    written."""
    import shutil

    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(MODELS_DIR / paper_from, models / "estimator_paper_xgb.json")
    shutil.copy(MODELS_DIR / hybrid_from, models / "estimator_hybrid_xgb.json")
    err = _refused_export(tmp_path, capsys, models, windows="20")
    assert (f"{models}: bundles of the wrong kind (expected 'paper' and 'hybrid'; run cosim "
            "train)") in err
    assert "converting the trees" not in err


def test_the_intact_graphs_pass_the_same_parity_check(shipped_export):
    """The same command on the intact builders: exit 0, every graph written, byte for byte the
    shipped file (the export is reproducible), each ``wrote`` line naming its file."""
    code, out, stdout = shipped_export.code, shipped_export.out_dir, shipped_export.stdout
    assert code == 0, shipped_export.stderr
    names = {"estimator.onnx", "estimator_ls.onnx", "estimator_paper.onnx", "estimator_xgb.onnx",
             "estimator_kalman.onnx"}
    assert {p.name for p in out.iterdir()} == names | {MANIFEST_NAME}
    from cosim.estimators.export import OUTPUT_FILES

    assert set(OUTPUT_FILES) == names  # what the command checks before building
    assert set(json.loads((out / MANIFEST_NAME).read_text())["exports"]) == names  # what it wrote
    for name in names:
        assert (out / name).read_bytes() == (MODELS_DIR / name).read_bytes(), name
        assert f"wrote {out / name}" in stdout
    assert "parity on 200 held-out windows" in stdout


# --------------------------------------------------------------------------------------------
# The build cache of a test run


def test_the_fmu_build_cache_of_a_test_run_is_a_temporary_folder(isolated_build_cache):
    from cosim.fmu.build import ensure_plant_fmu

    assert build_root() == isolated_build_cache
    assert not isolated_build_cache.is_relative_to(PROJECT_ROOT)
    fmu = ensure_plant_fmu()
    assert fmu.is_relative_to(isolated_build_cache / "fmu")


def test_build_root_defaults_to_the_projects_build_folder(monkeypatch):
    monkeypatch.delenv(BUILD_DIR_ENV)
    assert build_root() == PROJECT_ROOT / "build"


# --------------------------------------------------------------------------------------------
# The export's pieces: the report, the default's choice, the writer, the error measure


def test_the_export_announces_each_phase(shipped_export):
    lines = shipped_export.stderr.splitlines()
    started = [line[:-4] for line in lines if line.endswith(" ...")]
    prefix = "cosim export onnx: "
    assert started == [prefix + phase for phase in (
        f"reading the XGBoost bundles in {MODELS_DIR}",
        "converting the trees to ONNX (onnxmltools) and building the graphs",
        "parity of the LS graph on 200 held-out windows",
        "parity of the hybrid graph against native XGBoost",
        "parity of the study's graph against native XGBoost")]
    assert len(lines) == 2 * len(started) and all(line.startswith(prefix) for line in lines)


def test_the_kalman_graph_is_exported_within_its_parity(shipped_export):
    from cosim.estimators.export import KALMAN_RTOL

    models, report = shipped_export.models, shipped_export.report
    assert 0.0 < report["kalman_max_rel_error"] <= KALMAN_RTOL
    assert models["estimator_kalman.onnx"].graph.input[1].name == "state"


def test_a_kalman_parity_failure_is_refused_and_nothing_is_written(tmp_path, monkeypatch,
                                                                   capsys):
    from cosim.estimators import export

    real = export.kalman_model
    monkeypatch.setattr(export, "kalman_model", lambda seed=0: (real(seed, runs=1, blocks=5)[0],
                                                                2e-5))
    err = _refused_export(tmp_path, capsys)
    assert f"{MODELS_DIR}: ONNX parity check failed (relative error): Kalman 2e-05 > 1e-05" in err


def test_the_parity_report_holds_every_figure_within_its_limit(shipped_export):
    import json

    from cosim.estimators.export import PAPER_RTOL, PARITY_RTOL

    models, report = shipped_export.models, shipped_export.report
    assert set(report) >= {"windows", "plausible_windows", "ls_max_rel_error",
                           "ls_max_rel_error_all_windows", "hybrid_max_rel_error",
                           "hybrid_max_rel_error_all_windows", "paper_max_rel_error", "default"}
    assert report["windows"] == 200 and 150 < report["plausible_windows"] <= 200
    for key, limit in (("ls_max_rel_error", PARITY_RTOL), ("hybrid_max_rel_error", PARITY_RTOL),
                       ("paper_max_rel_error", PAPER_RTOL)):
        assert 0.0 < report[key] <= limit, key
    assert report["ls_max_rel_error_all_windows"] >= report["ls_max_rel_error"]
    assert report["hybrid_max_rel_error_all_windows"] >= report["hybrid_max_rel_error"]
    shipped_default = json.loads((MODELS_DIR / "estimator_training.json").read_text())[
        "default_estimator"]
    assert report["default"] == shipped_default
    chosen = "estimator_ls.onnx" if shipped_default == "ls" else "estimator_xgb.onnx"
    assert models["estimator.onnx"] is models[chosen]
    assert set(models) >= {"estimator.onnx", "estimator_ls.onnx", "estimator_paper.onnx",
                           "estimator_xgb.onnx"}


@pytest.mark.parametrize("content, expected", [
    (None, "ls"), ('{"default_estimator": "hybrid"}', "hybrid"),
    ('{"default_estimator": "ls"}', "ls"), ("{}", "ls"),
])
def test_the_default_estimator_follows_the_training_report(tmp_path, content, expected):
    from cosim.estimators.export import _default_kind

    if content is not None:
        (tmp_path / "estimator_training.json").write_text(content)
    assert _default_kind(tmp_path) == expected


@pytest.mark.parametrize("content, message", [
    ('{"default_estimator": "magic"}', "key 'default_estimator' = 'magic'; expected 'ls' or "
                                       "'hybrid'"),
    ("{not json", "cannot read the training report"),
    (b"\xff\xfe not text", "cannot read the training report"),
    ("[1, 2]", "expected a JSON object (the training report of cosim train), got list"),
])
def test_a_bad_training_report_is_a_user_error(tmp_path, content, message):
    from cosim.estimators.export import _default_kind

    report = tmp_path / "estimator_training.json"
    report.write_bytes(content) if isinstance(content, bytes) else report.write_text(content)
    with pytest.raises(UserError) as refused:
        _default_kind(tmp_path)
    assert str(refused.value).startswith(f"{tmp_path / 'estimator_training.json'}: ")
    assert message in str(refused.value)


def test_a_bad_training_report_stops_the_export_before_the_trees_are_converted(tmp_path,
                                                                              monkeypatch):
    """The report is read right after the bundles: a bad one is refused before any of the
    conversion and parity work (it used to be read only once the parity checks had run)."""
    pytest.importorskip("xgboost")
    import shutil

    from cosim.estimators import graphs
    from cosim.estimators.export import build_all

    for name in ("estimator_paper_xgb.json", "estimator_hybrid_xgb.json"):
        shutil.copy(MODELS_DIR / name, tmp_path / name)
    (tmp_path / "estimator_training.json").write_text("[1, 2]")

    def reached(*args, **kwargs):
        raise AssertionError("the trees were converted before the training report was read")

    monkeypatch.setattr(graphs, "convert_tree_models", reached)
    with pytest.raises(UserError, match="expected a JSON object"):
        build_all(tmp_path, n_windows=8)


def test_write_models_writes_each_graph_whole_and_leaves_no_temporary_file(tmp_path,
                                                                          shipped_export):
    from cosim.estimators.export import write_models

    models = shipped_export.models
    out = tmp_path / "a" / "b"
    written = write_models(models, out)
    assert written == [out / name for name in models]
    for name, model in models.items():
        assert (out / name).read_bytes() == model.SerializeToString()
    assert sorted(p.name for p in out.iterdir()) == sorted([*models, MANIFEST_NAME])


def test_the_relative_error_measure():
    import numpy as np

    from cosim.estimators.export import _relative_error

    a, b = np.array([1.0, 2.2, 0.0]), np.array([1.0, 2.0, 1e-9])
    assert _relative_error(a, b) == pytest.approx(1.0)  # |0 - 1e-9| / 1e-9
    floor = np.array([1.0, 1.0, 0.5])
    assert _relative_error(a, b, floor) == pytest.approx(0.1)  # 0.2 / 2.0 beats 1e-9 / 0.5
    assert _relative_error(np.zeros(2), np.zeros(2)) == 0.0


class _Stopped(Exception):
    """Raised by a stand-in to end an export once what a test looks at has happened."""


def test_build_all_defaults_to_the_documented_windows_and_seed_and_is_silent(monkeypatch,
                                                                             capsys):
    from cosim.estimators import export

    asked = {}

    def parity_windows(n_windows, seed, *args):
        asked.update(n_windows=n_windows, seed=seed)
        raise _Stopped

    monkeypatch.setattr(export, "parity_windows", parity_windows)
    with pytest.raises(_Stopped):
        export.build_all(MODELS_DIR)
    assert asked == {"n_windows": export.PARITY_WINDOWS, "seed": 0}
    assert capsys.readouterr().err == ""  # progress is off unless asked for


def test_bundles_without_a_training_range_export_graphs_with_an_empty_one(tmp_path,
                                                                        monkeypatch):
    """``training_range`` is optional in a bundle: the graphs then record ``{}`` (not null)."""
    import json

    from cosim.estimators import export

    for name in ("estimator_paper_xgb.json", "estimator_hybrid_xgb.json"):
        doc = json.loads((MODELS_DIR / name).read_text())
        del doc["training_range"]
        (tmp_path / name).write_text(json.dumps(doc))
    real = export.kalman_model
    monkeypatch.setattr(export, "kalman_model", lambda seed=0: (real(seed, runs=1, blocks=5)[0],
                                                                0.0))
    models, _ = export.build_all(tmp_path, n_windows=20, seed=0)
    for name in ("estimator_paper.onnx", "estimator_xgb.onnx", "estimator_ls.onnx"):
        metadata = {p.key: p.value for p in models[name].metadata_props}
        assert metadata["training_range"] == "{}", name


def test_two_wrong_graphs_are_both_named_in_one_refusal(tmp_path, monkeypatch, capsys):
    from cosim.estimators import graphs

    for builder in ("build_ls_graph", "build_hybrid_graph"):
        monkeypatch.setattr(graphs, builder, _wrong_sample_time(getattr(graphs, builder)))
    err = _refused_export(tmp_path, capsys)
    number = r"[0-9.]+(e[-+]\d+)?"
    assert re.search(rf"ONNX parity check failed \(relative error\): LS {number} > 0\.0001; "
                     rf"hybrid {number} > 0\.0001$", err, re.MULTILINE), err


def _recomputed_report(models, history) -> dict:
    """The parity report's figures recomputed from the exported graphs and the native models
    on ``history``: the plausible windows (positive, finite LS gain), the LS and hybrid errors
    on them (scale floor |G0|) and on all windows, the study's graph's error on the last three
    rows (no floor)."""
    import json

    import numpy as np

    from cosim.estimators import export
    from cosim.estimators.runtime import (hybrid_correction, load_xgb_bundle, ls_fit_windows,
                                          predict_bundle, predict_windows)

    doc = json.loads((MODELS_DIR / "estimator_hybrid_xgb.json").read_text())
    t_s, noise = doc["sample_time_s"], doc["noise_std_um"]

    def run(name, h):
        return export._session(models[name]).run(["params"], {"history": h})[0].astype(
            np.float64)

    ls_ref, _ = ls_fit_windows(history, t_s, noise)
    plausible = (ls_ref[:, 3] > 0) & np.all(np.isfinite(ls_ref), axis=1)
    floor = export._scale_floor()
    _, hybrid_regs, hybrid_doc = load_xgb_bundle(MODELS_DIR / "estimator_hybrid_xgb.json")
    hy_ref = predict_windows("hybrid", hybrid_regs, history, t_s, noise,
                             **hybrid_correction(hybrid_doc))
    _, paper_regs, _ = load_xgb_bundle(MODELS_DIR / "estimator_paper_xgb.json")
    h3 = np.ascontiguousarray(history[:, -3:, :])
    rows = np.column_stack([h3[:, 2, 0], h3[:, 1, 0], h3[:, 0, 0], h3[:, 2, 1], h3[:, 1, 1]])
    figures = {"windows": history.shape[0], "plausible_windows": int(plausible.sum()),
               "paper_max_rel_error": export._relative_error(
                   run("estimator_paper.onnx", h3), predict_bundle(paper_regs, rows).astype(
                       np.float64))}
    for key, graph, ref in (("ls", "estimator_ls.onnx", ls_ref),
                            ("hybrid", "estimator_xgb.onnx", hy_ref)):
        out = run(graph, history)
        figures[f"{key}_max_rel_error"] = export._relative_error(out[plausible], ref[plausible],
                                                                 floor)
        figures[f"{key}_max_rel_error_all_windows"] = export._relative_error(out, ref, floor)
    return figures


def _held_out_args(n_windows: int, seed: int) -> tuple:
    import json

    doc = json.loads((MODELS_DIR / "estimator_hybrid_xgb.json").read_text())
    return n_windows, seed, doc["window_length"], doc["sample_time_s"], doc["noise_std_um"]


def test_the_parity_report_is_the_errors_it_names_on_the_windows_it_names(shipped_export):
    from cosim.estimators import export

    report = shipped_export.report
    expected = _recomputed_report(shipped_export.models, export.parity_windows(
        *_held_out_args(200, 1)))
    assert {key: report[key] for key in expected} == expected


def test_implausible_and_weakly_scaled_windows_count_as_the_report_says(monkeypatch):
    """Held-out windows the population never gives, each where a rule of the report decides:
    y negated (LS gain < 0: not plausible), y = 0 (gain exactly 0: not plausible), v x 1000
    (gain 0.18 > 0: plausible, and an estimate far below |G0|, where the scale floor sets the
    relative error)."""
    from cosim.estimators import export

    real_windows, real_kalman = export.parity_windows, export.kalman_model

    def with_odd_windows(*args):
        history = real_windows(*args)
        history[1, :, 0] *= -1.0
        history[2, :, 1] *= 1e3
        history[3, :, 0] = 0.0
        return history

    monkeypatch.setattr(export, "parity_windows", with_odd_windows)
    monkeypatch.setattr(export, "kalman_model",
                        lambda seed=0: (real_kalman(seed, runs=1, blocks=5)[0], 0.0))
    models, report = export.build_all(MODELS_DIR, n_windows=20, seed=1)
    expected = _recomputed_report(models, with_odd_windows(*_held_out_args(20, 1)))
    assert expected["plausible_windows"] == 18
    assert {key: report[key] for key in expected} == expected


def test_a_window_without_a_plausible_ls_fit_is_left_out_of_the_ls_figures(monkeypatch):
    """A held-out window that is not finite (a diverged run's) counts among the windows, not
    among the plausible ones: the check still runs on the others, and the all-windows figure
    says that one was not finite."""
    import numpy as np

    from cosim.estimators import export

    real_windows, real_kalman = export.parity_windows, export.kalman_model

    def with_a_dead_window(*args):
        history = real_windows(*args)
        history[0, -5:, 0] = np.nan
        return history

    monkeypatch.setattr(export, "kalman_model",
                        lambda seed=0: (real_kalman(seed, runs=1, blocks=5)[0], 0.0))
    _, clean = export.build_all(MODELS_DIR, n_windows=20, seed=1)
    monkeypatch.setattr(export, "parity_windows", with_a_dead_window)
    _, report = export.build_all(MODELS_DIR, n_windows=20, seed=1)
    assert report["windows"] == 20
    assert clean["plausible_windows"] == 20 and report["plausible_windows"] == 19
    assert np.isfinite(report["ls_max_rel_error"]) and report["ls_max_rel_error"] <= 1e-4
    assert not np.isfinite(report["ls_max_rel_error_all_windows"])


def test_a_training_report_that_chose_the_hybrid_makes_it_the_default_file(tmp_path,
                                                                          monkeypatch):
    import json
    import shutil

    from cosim.estimators import export

    for name in ("estimator_paper_xgb.json", "estimator_hybrid_xgb.json"):
        shutil.copy(MODELS_DIR / name, tmp_path / name)
    (tmp_path / "estimator_training.json").write_text(json.dumps({"default_estimator": "hybrid"}))
    real = export.kalman_model
    monkeypatch.setattr(export, "kalman_model", lambda seed=0: (real(seed, runs=1, blocks=5)[0],
                                                                0.0))
    models, report = export.build_all(tmp_path, n_windows=20, seed=0)
    assert report["default"] == "hybrid"
    assert models["estimator.onnx"] is models["estimator_xgb.onnx"]


def test_an_error_exactly_at_its_limit_passes(shipped_export, monkeypatch):
    """The limits are inclusive: with each limit set to the figure the export measures (LS and
    hybrid share theirs: the larger of the two), the same export passes."""
    from cosim.estimators import export

    measured = shipped_export.report
    real = export.kalman_model
    monkeypatch.setattr(export, "PARITY_RTOL", max(measured["ls_max_rel_error"],
                                                   measured["hybrid_max_rel_error"]))
    monkeypatch.setattr(export, "PAPER_RTOL", measured["paper_max_rel_error"])
    monkeypatch.setattr(export, "kalman_model",
                        lambda seed=0: (real(seed, runs=1, blocks=5)[0], export.KALMAN_RTOL))
    _, report = export.build_all(MODELS_DIR, n_windows=200, seed=1)
    for key in ("ls_max_rel_error", "hybrid_max_rel_error", "paper_max_rel_error"):
        assert report[key] == measured[key], key
    assert report["kalman_max_rel_error"] == export.KALMAN_RTOL
