"""A plain (non-editable) install works from any folder: the wheel ships the data folders.

The wheel is built from a copy of the source tree (so the checkout's ``build/`` stays as it
was), installed with ``pip install --no-deps --target`` (the dependencies are this
environment's: fast and offline), and the README's first command is run with it from an empty
temporary folder.
"""

import hashlib
import os
import shlex
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from cosim.paths import DATA_FOLDERS
from shipped_outputs import pinned_for_this_machine

ROOT = Path(__file__).resolve().parent.parent
SOURCE_ITEMS = ("cosim", *DATA_FOLDERS, "pyproject.toml", "setup.py", "MANIFEST.in", "README.md",
                "LICENSE")


def first_readme_command() -> str:
    """The first line of the README's first shell block: ``pip install . && <command>``."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    block = text.split("```sh\n", 1)[1].split("```", 1)[0]
    return block.splitlines()[0]


def _copy_source(target: Path) -> Path:
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "build", "*.egg-info", "*.fmu")
    for name in SOURCE_ITEMS:
        source = ROOT / name
        if source.is_dir():
            shutil.copytree(source, target / name, ignore=ignore)
        else:
            shutil.copy2(source, target / name)
    return target


def _build_wheel(source: Path, out: Path) -> Path:
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(out), str(source)], check=True, stdin=subprocess.DEVNULL,
                   capture_output=True)
    (wheel,) = out.glob("cosim-*.whl")
    return wheel


def _data_files(folder: Path) -> set[str]:
    return {p.relative_to(ROOT).as_posix() for p in folder.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts and p.suffix not in (".fmu", ".pyc")}


def test_the_first_readme_command_is_a_plain_install_and_a_run():
    command = first_readme_command()
    assert command.startswith("pip install . && cosim "), command


@pytest.mark.slow
def test_wheel_ships_the_data_and_the_first_readme_command_runs_from_any_folder(tmp_path):
    wheel = _build_wheel(_copy_source(tmp_path / "src"), tmp_path / "dist")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
    expected = set()
    for folder in DATA_FOLDERS:
        expected |= {f"cosim/_data/{name}" for name in _data_files(ROOT / folder)}
    assert expected - names == set(), "data files missing from the wheel"
    assert "cosim/cli.py" in names and "cosim/loop/scenario.py" in names
    with zipfile.ZipFile(wheel) as archive:
        (metadata,) = [n for n in names if n.endswith(".dist-info/METADATA")]
        fields = archive.read(metadata).decode("utf-8").split("\n\n", 1)[0].splitlines()
        (licence_file,) = [n for n in names if n.endswith(".dist-info/licenses/LICENSE")]
        assert archive.read(licence_file) == (ROOT / "LICENSE").read_bytes()
    assert "License-Expression: MIT" in fields and "License-File: LICENSE" in fields
    assert not any(f.startswith("Classifier: License ::") for f in fields)  # deprecated form

    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target",
                    str(site), str(wheel)], check=True, stdin=subprocess.DEVNULL,
                   capture_output=True)
    work = tmp_path / "elsewhere"
    work.mkdir()
    # as a user has it: no test-session build folder (conftest sets one), a cache of its own
    env = {key: value for key, value in os.environ.items() if key != "COSIM_BUILD_DIR"}
    env.update(PYTHONPATH=str(site), COSIM_CACHE_DIR=str(tmp_path / "cache"))
    argv = shlex.split(first_readme_command().split("&&", 1)[1])
    assert argv[0] == "cosim"
    where = subprocess.run([sys.executable, "-c", "import cosim.paths as p; print(p.INSTALLED, "
                            "p.MODELS_DIR)"], cwd=work, env=env, check=True,
                           capture_output=True, text=True).stdout
    assert where.startswith("True ") and str(site) in where, where
    proc = subprocess.run([str(site / "bin" / "cosim"), *argv[1:]], cwd=work, env=env,
                          capture_output=True, text=True, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    (folder,) = (work / "results").iterdir()
    for name in ("timeseries.csv", "metrics.json", "plot.png"):
        assert (folder / name).is_file(), name
    digest = hashlib.sha256((folder / "timeseries.csv").read_bytes()).hexdigest()
    pinned = pinned_for_this_machine()
    if pinned is not None:
        expected = pinned[f"results/{folder.name}/timeseries.csv"]
    else:  # no digests of this machine (tests/shipped_outputs.py): the checkout's own run
        own = tmp_path / "checkout_run"
        subprocess.run([sys.executable, "-m", "cosim.cli", *argv[1:-1], str(own)], cwd=ROOT,
                       check=True, capture_output=True, stdin=subprocess.DEVNULL)
        expected = hashlib.sha256((own / folder.name / "timeseries.csv").read_bytes()).hexdigest()
    assert digest == expected, "the installed package runs a different loop than the checkout"
    assert not (tmp_path / "src" / "build" / "fmu").exists()
    assert (tmp_path / "cache" / "fmu").is_dir(), "the plant FMU is built in the user cache"


@pytest.mark.parametrize("module, argv, extra", [
    ("xgboost", ["train", "--quick"], "train"),
    ("onnxmltools", ["export", "onnx"], "train"),
    ("distributed", ["sweep", "monte_carlo", "--dask", "local:1"], "dask"),
])
def test_a_missing_optional_library_names_the_extra_to_install(module, argv, extra, tmp_path,
                                                               monkeypatch, capsys):
    from cosim.cli import main

    monkeypatch.setitem(sys.modules, module, None)  # import of it raises ImportError
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"pip install 'cosim[{extra}]'" in err and "Traceback" not in err
    # the README installs from a clone (pip install .), where 'cosim[...]' asks the index for a
    # project of that name: the message gives the clone's form too
    assert f"pip install '.[{extra}]'" in err
    assert not any(tmp_path.iterdir()), "nothing is written before the check"
