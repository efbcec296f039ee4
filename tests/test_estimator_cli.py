"""`cosim train` and `cosim export onnx`: reproducible artifacts, parity, clear errors."""

import json

import numpy as np
import pytest

from cosim.estimators import runtime as es
from cosim.cli import main


def test_export_without_trained_models_is_a_user_error(tmp_path, capsys):
    assert main(["export", "onnx", "--out", str(tmp_path), "--models", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "estimator_paper_xgb.json" in err and "Traceback" not in err
    assert not list(tmp_path.glob("*.onnx"))


def test_corrupt_bundle_is_refused(tmp_path, capsys):
    (tmp_path / "estimator_paper_xgb.json").write_text("{not json")
    assert main(["export", "onnx", "--out", str(tmp_path)]) == 2
    assert "not valid JSON" in capsys.readouterr().err


@pytest.mark.parametrize("kalman_xgb", [False, True], ids=["train", "kalman-xgb"])
def test_quick_and_update_shipped_are_refused_together_before_any_training(kalman_xgb,
                                                                          monkeypatch, capsys):
    """`cosim train --quick --update-shipped` trained on the reduced data and grid and wrote
    the result over the shipped models/ files (exit 0).  Refused, exit 2, nothing trained."""
    from cosim.estimators import kalman_xgb_training, training
    from cosim.paths import MODELS_DIR

    def trained(*args, **kwargs):
        raise AssertionError("trained with --quick into the shipped models/")

    monkeypatch.setattr(training, "train_all", trained)
    monkeypatch.setattr(kalman_xgb_training, "train_kalman_xgb", trained)
    before = {p.name: p.read_bytes() for p in MODELS_DIR.iterdir() if p.is_file()}
    command = ["train", "--quick", "--update-shipped"] + (["--kalman-xgb"] if kalman_xgb else [])
    assert main(command) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("cosim: error: --quick and --update-shipped exclude each other")
    assert {p.name: p.read_bytes() for p in MODELS_DIR.iterdir() if p.is_file()} == before


@pytest.mark.slow
def test_quick_train_is_reproducible_and_exports_with_parity(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["train", "--quick", "--seed", "3", "--out", str(a)]) == 0
    assert main(["train", "--quick", "--seed", "3", "--out", str(b)]) == 0
    captured = capsys.readouterr()
    out = captured.out
    assert "mean nu-gap to the true plant" in out and "paper grid picks" in out
    for phase in ("generating the study's data set", "training the hybrid estimator",
                  "evaluating every estimator"):  # no silent phase
        assert f"cosim train: {phase}" in captured.err
    for name in ("estimator_paper_xgb.json", "estimator_hybrid_xgb.json"):
        assert json.loads((a / name).read_text())["models"] == json.loads((b / name).read_text())["models"]
    from cosim.estimators.training import OUTPUT_FILES

    assert sorted(p.name for p in a.iterdir()) == sorted([*OUTPUT_FILES, "cosim-manifest.json"])
    report = json.loads((a / "estimator_training.json").read_text())
    assert set(report["tables"]) == {"heldout_plants", "heldout_inputs", "identified_sweep"}
    assert main(["export", "onnx", "--out", str(a), "--windows", "400"]) == 0
    captured = capsys.readouterr()
    assert "parity on 400 held-out windows" in captured.out
    assert "cosim export onnx: parity of the hybrid graph" in captured.err
    history = np.random.default_rng(0).normal(5, 1, (3, 1000, 2)).astype(np.float32)
    for name in ("estimator.onnx", "estimator_xgb.onnx"):
        f = es.load_onnx_estimator(a / name)
        assert f.predict(history).shape == (3, 4)
    hybrid = es.make_estimator("xgb", path=a / "estimator_hybrid_xgb.json")
    onnx_xgb = es.load_onnx_estimator(a / "estimator_xgb.onnx")
    assert np.allclose(onnx_xgb.predict(history[:1]), hybrid.predict(history[:1]), rtol=1e-4)
    paper = es.load_onnx_estimator(a / "estimator_paper.onnx")
    assert paper.window_length == 3 and paper.metadata["cosim.estimator"] == "paper"


def test_shipped_artifacts_are_the_exports_of_the_shipped_bundles(shipped_export):
    """A fresh export of the shipped bundles is every shipped ONNX file, byte for byte."""
    from cosim.paths import MODELS_DIR

    assert shipped_export.code == 0, shipped_export.stderr
    assert set(shipped_export.models) == {"estimator.onnx", "estimator_ls.onnx",
                                          "estimator_paper.onnx", "estimator_xgb.onnx",
                                          "estimator_kalman.onnx"}
    for name, model in shipped_export.models.items():
        assert model.SerializeToString() == (MODELS_DIR / name).read_bytes(), name


def test_phase_log_announces_each_phase_and_its_duration():
    import io

    from cosim.progress import PhaseLog

    stream = io.StringIO()
    log = PhaseLog("cosim x", stream=stream)
    log.start("one")
    log.start("two")
    log.done()
    log.done()
    lines = stream.getvalue().splitlines()
    assert lines[0] == "cosim x: one ..." and lines[2] == "cosim x: two ..."
    assert lines[1].startswith("cosim x: one done (") and lines[3].startswith("cosim x: two done (")
    assert len(lines) == 4
    silent = io.StringIO()
    PhaseLog("cosim x", enabled=False, stream=silent).start("one")
    assert silent.getvalue() == ""


@pytest.mark.parametrize("words, name", [
    (["export", "onnx"], "estimator.onnx"),
    (["train", "--quick"], "estimator_training.json"),
    (["train", "--quick", "--kalman-xgb"], "estimator_kalman_xgb.onnx"),
])
def test_a_users_file_of_an_output_name_is_refused_before_any_work(words, name, tmp_path,
                                                                   capsys, monkeypatch):
    from cosim.estimators import export, kalman_xgb_training, training

    def no_work(*args, **kwargs):
        raise AssertionError("the work started before the user's file was refused")

    for module, function in ((export, "build_all"), (training, "train_all"),
                             (kalman_xgb_training, "train_kalman_xgb")):
        monkeypatch.setattr(module, function, no_work)
    mine = tmp_path / name
    mine.write_text("mine")
    assert main([*words, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"{mine}: exists and is not listed in its folder's cosim-manifest.json" in err
    assert mine.read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]
