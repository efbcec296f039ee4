"""The command-line frame: usage errors exit 2 with one message, every command has --help."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cosim import __version__
from cosim.cli import COMMANDS, build_parser, main


def test_no_command_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    assert "usage: cosim" in capsys.readouterr().err


def test_unknown_command_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as info:
        main(["no-such-command"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "cosim: error:" in err and "no-such-command" in err


@pytest.mark.parametrize("argv, usage", [
    (["export", "fmu", "--bogus"], "usage: cosim export fmu "),
    (["run", "square_cs", "--bogus", "x"], "usage: cosim run "),
    (["export", "--bogus"], "usage: cosim export "),
    (["--bogus"], "usage: cosim "),
    (["--bogus", "run", "square_cs"], "usage: cosim [-h]"),  # a top-level option: top's usage
])
def test_an_unknown_option_is_refused_with_its_commands_usage(argv, usage, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(usage)
    bogus = [w for w in argv if w in ("--bogus", "x")]
    assert err.endswith("cosim: error: unrecognized arguments: " + " ".join(bogus) + "\n")


def test_version(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert __version__ in capsys.readouterr().out


def test_the_command_table_is_not_empty():
    assert len(COMMANDS) >= 8  # run, design, train, report, sweep, export x3, new ...


@pytest.mark.parametrize("words", [command.words for command in COMMANDS])
def test_every_command_has_help(words, capsys):
    build_parser()  # every command configures its parser
    with pytest.raises(SystemExit) as info:
        main([*words, "--help"])
    assert info.value.code == 0
    assert "usage: cosim" in capsys.readouterr().out


def test_console_script_runs_as_module():
    done = subprocess.run(
        [sys.executable, "-m", "cosim.cli", "--version"], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0 and __version__ in done.stdout


def test_the_library_carries_no_argparse():
    package = Path(__file__).resolve().parent.parent / "cosim"
    offenders = [p.relative_to(package).as_posix() for p in package.rglob("*.py")
                 if p.name != "cli.py" and "argparse" in p.read_text(encoding="utf-8")]
    assert offenders == []


def test_help_imports_no_library_module():
    code = ("import sys; from cosim.cli import build_parser; build_parser(); "
            "print(sorted(m for m in sys.modules if m.startswith('cosim.')))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "['cosim.cli', 'cosim.errors', 'cosim.paths']"


def test_the_cli_plant_kinds_are_the_schema_s():
    from cosim.cli import PLANT_KINDS
    from cosim.sweep import PLANT_KINDS as SWEEP_PLANT_KINDS

    assert sorted(PLANT_KINDS) == sorted(SWEEP_PLANT_KINDS)


@pytest.mark.parametrize("group", sorted({c.words[0] for c in COMMANDS if len(c.words) > 1}))
def test_a_group_without_its_sub_command_lists_them_and_exits_2(group, capsys):
    assert main([group]) == 2
    err = capsys.readouterr().err
    leaves = [c.words[1] for c in COMMANDS if c.words[0] == group and len(c.words) > 1]
    assert f"usage: cosim {group}" in err
    assert f"cosim: error: cosim {group}: expected one of {', '.join(leaves)}" in err


@pytest.mark.parametrize("words", [["design"], ["train", "--quick"], ["export", "onnx"]])
@pytest.mark.parametrize("seed", ["-1", "1.5", "x", "2147483648", "99999999999999999999"])
def test_a_seed_that_is_not_a_non_negative_integer_is_a_usage_error(words, seed, tmp_path,
                                                                    capsys):
    out = [] if words == ["design"] else ["--out", str(tmp_path / "out")]
    with pytest.raises(SystemExit) as info:
        main([*words, *out, "--seed", seed])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert f"argument --seed: '{seed}': expected an integer 0..2147483647" in err
    assert "Traceback" not in err and not (tmp_path / "out").exists()


def test_a_kalman_xgb_training_seed_beyond_its_scenarios_seeds_names_the_seed(tmp_path, capsys):
    """The training draws scenario seeds 10000 + 100000 seed + case: a seed whose scenarios
    would leave 0..2^31-1 is refused as ``--seed``, before anything runs (it was refused as
    an internal scenario's seed after the drawing started)."""
    pytest.importorskip("xgboost")
    from cosim.estimators.kalman_xgb_training import SEED_MAX, SEED_OFFSET, SEEDS_PER_DRAW

    assert SEED_OFFSET + SEEDS_PER_DRAW * SEED_MAX + SEEDS_PER_DRAW - 1 <= 2**31 - 1
    assert SEED_OFFSET + SEEDS_PER_DRAW * (SEED_MAX + 1) + SEEDS_PER_DRAW - 1 > 2**31 - 1
    out = tmp_path / "out"
    assert main(["train", "--kalman-xgb", "--quick", "--out", str(out),
                 "--seed", str(SEED_MAX + 1)]) == 2
    err = capsys.readouterr().err
    assert f"--seed {SEED_MAX + 1}: with --kalman-xgb expected an integer 0..{SEED_MAX}" in err
    assert "Traceback" not in err and not any(out.glob("*.onnx")) and not any(out.glob("*.json"))


@pytest.mark.parametrize("windows", ["0", "100001"])
def test_export_onnx_refuses_a_parity_window_count_out_of_range(windows, tmp_path, capsys):
    pytest.importorskip("xgboost")
    out = tmp_path / "out"
    assert main(["export", "onnx", "--out", str(out), "--windows", windows]) == 2
    err = capsys.readouterr().err
    assert f"--windows {windows}: expected an integer 1..100000" in err
    assert "Traceback" not in err and not any(out.glob("*.onnx"))


@pytest.mark.parametrize("argv, says", [
    (["export", "onnx", "--windows", "0"], "--windows 0: expected an integer 1..100000"),
    (["export", "onnx", "--models", "no/such"], "--models no/such: does not exist"),
    (["train", "--kalman-xgb", "--seed", "21474"], "--seed 21474: with --kalman-xgb expected "
                                                   "an integer 0..21473"),
])
def test_a_bad_argument_is_said_before_the_missing_train_extra(argv, says, tmp_path,
                                                               monkeypatch, capsys):
    """Without the [train] extra the install message came first, and the wrong argument was
    said only once it was installed (21473: kalman_xgb_training.SEED_MAX, pinned in
    test_a_kalman_xgb_training_seed_beyond_its_scenarios_seeds_names_the_seed)."""
    from cosim.estimators.kalman_xgb_training import SEED_MAX

    assert SEED_MAX == 21473
    monkeypatch.setitem(sys.modules, "xgboost", None)  # import of it raises ImportError
    monkeypatch.chdir(tmp_path)
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"cosim: error: {says}") and "pip install" not in line
    assert not any(tmp_path.iterdir())
    assert main([*argv[:2], "--out", str(tmp_path / "out")]) == 2
    assert "pip install 'cosim[train]'" in capsys.readouterr().err


def test_export_onnx_refuses_a_models_path_that_is_not_a_folder_naming_the_option(tmp_path,
                                                                                  capsys):
    """It was blamed on afile/estimator_paper_xgb.json ('Not a directory')."""
    pytest.importorskip("xgboost")
    (tmp_path / "afile").write_text("mine")
    out = tmp_path / "out"
    for models, said in (("afile", "is not a folder"), ("no/such", "does not exist")):
        assert main(["export", "onnx", "--models", str(tmp_path / models),
                     "--out", str(out)]) == 2
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert line == (f"cosim: error: --models {tmp_path / models}: {said}; expected the "
                        "folder of the bundles of cosim train (estimator_paper_xgb.json, "
                        "estimator_hybrid_xgb.json)")
    assert not out.exists() and (tmp_path / "afile").read_text() == "mine"


@pytest.mark.parametrize("options, named, suite", [
    (["--suite-file", "missing.toml"], "--suite-file", "drift"),
    (["--quick", "--plant", "fmu"], "--plant", "drift"),
    (["--suite", "drift", "--scenarios", "x", "--design-json", "y"], "--scenarios, --design-json",
     "study"),
    (["--suite", "drift", "--quick"], "--quick", "study"),
])
def test_report_refuses_an_option_of_the_other_suite(options, named, suite, tmp_path, capsys):
    """Not ignored: `--plant fmu` without `--suite drift` would run on the LTI plant anyway."""
    assert main(["report", *options, "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert f"cosim: error: {named}: " in err and f"only with --suite {suite}" in err
    assert not (tmp_path / "r").exists()


def test_a_scenario_path_that_is_not_a_file_says_what_it_is(tmp_path, capsys):
    folder = tmp_path / "sc"
    folder.mkdir()
    broken = tmp_path / "link.toml"
    broken.symlink_to(tmp_path / "missing.toml")
    loop = tmp_path / "loop1"  # a loop of links was "a symbolic link to a missing file"
    loop.symlink_to(tmp_path / "loop2")
    (tmp_path / "loop2").symlink_to(loop)
    for path, says in ((folder, "is a folder; expected a scenario TOML file"),
                       (Path("/dev/null"), "is not a regular file"),
                       (broken, "a symbolic link to a missing target; expected a scenario TOML "
                                "file"),
                       (loop, "a loop of symbolic links; expected a scenario TOML file")):
        assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
        assert f"cosim: error: {path}: {says}" in capsys.readouterr().err
    assert main(["sweep", str(folder)]) == 2
    assert "is a folder; expected a sweep TOML file" in capsys.readouterr().err


@pytest.mark.parametrize("words, argument", [
    (["design", "--json", ""], "--json"), (["design", "--plants", ""], "--plants"),
    (["design", "--design-inputs", ""], "--design-inputs"), (["run", ""], "SCENARIO"),
    (["run", "square_cs", ""], "SCENARIO"), (["sweep", ""], "SWEEP.toml"),
    (["report", "--scenarios", ""], "--scenarios"),
    (["report", "--design-json", ""], "--design-json"),
    (["report", "--suite", "drift", "--suite-file", ""], "--suite-file"),
    (["new", "sweep", "x", "--base", ""], "--base"),
    (["export", "onnx", "--models", ""], "--models"),
    (["export", "controller-fmu", "--scenario", ""], "--scenario"),
    (["export", "ssp", ""], "SCENARIO"),
])
def test_an_empty_path_argument_is_a_usage_error_naming_it(words, argument, tmp_path, monkeypatch,
                                                           capsys):
    """An empty path was the working folder: `--json ""` was blamed on `.` and `cosim run ""`
    said `: is a folder`; `report --scenarios ""` looked for the study's files here."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as info:
        main(words)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert f"cosim: error: argument {argument}: is empty; expected a path" in err
    assert "Traceback" not in err and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("words", [
    ["sweep", "monte_carlo", "--workers", "0"],
    ["sweep", "monte_carlo", "--dask", "local:0"],
    ["sweep", "monte_carlo", "--dask", "local:100000"],
    ["sweep", "monte_carlo", "--workers", "100000"],
    ["export", "onnx", "--models", "no/such/folder"],
])
def test_a_refused_command_leaves_no_output_folder(words, tmp_path, monkeypatch, capsys):
    """Not even an empty one: the sweep's default results/sweeps/<name>/, export onnx's
    build/models/ (or its --out) are made only once the command gets that far."""
    monkeypatch.chdir(tmp_path)
    assert main(words) == 2
    assert "cosim: error:" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
    assert main([*words, "--out", "a/b"]) == 2
    assert list(tmp_path.iterdir()) == []


def test_a_bare_name_runs_the_shipped_scenario_and_notes_the_local_copy_it_leaves(
        tmp_path, monkeypatch, capsys):
    """``cosim run square_cs`` runs the shipped file; a ``square_cs.toml`` of the user's in
    the working folder is named on stderr as not used (``cosim run square_cs.toml`` runs it)."""
    from cosim.paths import SCENARIOS_DIR

    monkeypatch.chdir(tmp_path)
    own = (SCENARIOS_DIR / "square_cs.toml").read_text().replace("duration_s = 6.0",
                                                                  "duration_s = 0.04")
    assert "duration_s = 0.04" in own
    (tmp_path / "square_cs.toml").write_text(own)
    words = ["--plant", "lti", "--duration", "0.05", "--out", "o"]
    assert main(["run", "square_cs", *words]) == 0
    err = capsys.readouterr().err
    assert ("note: square_cs is the shipped scenario square_cs.toml; the square_cs.toml here is "
            "not used (name it square_cs.toml to run it)") in err
    assert main(["run", "square_cs.toml", "--plant", "lti", "--out", "o2"]) == 0
    assert "note:" not in capsys.readouterr().err
    metrics = json.loads((tmp_path / "o2" / "square_cs" / "metrics.json").read_text())
    assert metrics["steps"] == 40  # the user's own file
    # named as well, the copy is not "not used": no note, and the two runs' shared name is the
    # one problem said
    assert main(["run", "square_cs", "square_cs.toml", "--plant", "lti", "--out", "o3"]) == 2
    err = capsys.readouterr().err
    assert "note:" not in err and "given twice" in err
    # an argument that is a link to itself: its own one-line error, not a traceback from the
    # note's check
    (tmp_path / "loop.toml").symlink_to(tmp_path / "loop.toml")
    assert main(["run", "square_cs", "loop.toml", "--plant", "lti", "--out", "o4"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "cosim: error: loop.toml" in err


def test_a_ctrl_c_while_the_command_loads_is_an_interrupt_not_a_traceback():
    """The ``cosim`` command's entry (cosim.__main__) loads the CLI itself: a KeyboardInterrupt
    while the modules load (here raised by an import hook at ``cosim.cli``) ends as every
    later Ctrl-C does."""
    code = ("import sys\n"
            "class Interrupting:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name == 'cosim.cli':\n"
            "            raise KeyboardInterrupt\n"
            "sys.meta_path.insert(0, Interrupting())\n"
            "from cosim.__main__ import main\n"
            "sys.exit(main())\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert (result.returncode, result.stderr) == (130, "cosim: interrupted\n")
    normal = subprocess.run([sys.executable, "-m", "cosim", "--version"], capture_output=True,
                            text=True, timeout=120)
    assert normal.returncode == 0 and normal.stdout.startswith("cosim ")


def test_a_ctrl_c_while_the_arguments_are_read_is_an_interrupt(monkeypatch, capsys):
    from cosim import cli

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted)
    assert main(["run", "square_cs"]) == 130
    assert capsys.readouterr().err == "cosim: interrupted\n"


def test_a_progress_bar_on_a_log_is_a_line_now_and_then(capsys, monkeypatch):
    """On a stderr that is not a terminal (a CI log; here pytest's capture) a bar is drawn at
    most every 5 s, in plain characters, each drawing a line of its own: it wrote ten
    carriage-return frames a second of block characters into the log, then (at 5 s) frames
    joined by carriage returns on one line.  On a terminal it keeps tqdm's defaults."""
    import io
    import time

    import cosim.progress
    from cosim.progress import NON_TERMINAL_INTERVAL_S, progress_bar

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    logged = progress_bar(total=10)
    assert logged.mininterval == NON_TERMINAL_INTERVAL_S == 5.0 and logged.ascii is True
    logged.close()
    capsys.readouterr()
    terminal = progress_bar(total=10, file=Terminal())
    assert terminal.mininterval == 0.1
    terminal.close()
    for _ in progress_bar(range(1000), desc="x"):
        pass
    err = capsys.readouterr().err
    assert "█" not in err and "\r" not in err
    assert err.endswith("\n") and [line[:2] for line in err.splitlines()] == ["x:"] * 2
    monkeypatch.setattr(cosim.progress, "NON_TERMINAL_INTERVAL_S", 0.01)
    for _ in progress_bar(range(5), desc="y", miniters=1):
        time.sleep(0.02)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) >= 3 and all(line.startswith("y:") for line in lines), lines
    assert lines[-1].startswith("y: 100%")


def test_a_progress_bar_on_a_log_writes_no_blank_line_nor_trailing_spaces(capsys, monkeypatch):
    """tqdm erases in place with spaces: a shorter drawing is padded to the longer one's width,
    and a bar with leave=False (the bar of cosim run) clears itself with a drawing of spaces
    alone, which on a log became a line of blanks after the bar."""
    import time

    import cosim.progress
    from cosim.progress import progress_bar

    monkeypatch.setattr(cosim.progress, "NON_TERMINAL_INTERVAL_S", 0.01)
    bar = progress_bar(total=3, desc="z", leave=False, miniters=1, mininterval=0.1)
    for postfix in ("x" * 30, "x", ""):
        time.sleep(0.15)  # past tqdm's mininterval of 0.1 s
        bar.set_postfix_str(postfix, refresh=False)
        bar.update(1)
    bar.close()
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) >= 3 and err.endswith("\n") and "\r" not in err
    assert all(line.startswith("z:") and line == line.rstrip() for line in lines), lines


@pytest.mark.parametrize("words, option, shipped", [
    (["design"], "--plants", "models/plants.toml"),
    (["design"], "--design-inputs", "models/design.toml"),
    (["report"], "--design-json", "models/design.json"),
])
def test_a_default_of_the_shipped_models_is_said_to_be_the_shipped_file(words, option, shipped,
                                                                       capsys):
    """From an install, "default models/plants.toml" read as a file of the working folder; a
    models/plants.toml there is not read."""
    with pytest.raises(SystemExit):
        main([*words, "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert f"{option} PATH" in help_text
    assert f"(default: the shipped {shipped}" in help_text
