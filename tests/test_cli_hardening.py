"""The command line before any work: methods, config files, output places, option names, inputs."""

from __future__ import annotations

import os
import re
import shutil
import stat
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

import macif.batch
from macif.batch import BatchOutcome
from macif.cli import cli
from macif.stem import STEM_METHODS


def _lines(result) -> list[str]:
    return [line for line in result.output.splitlines() if line.strip()]


@pytest.fixture
def batch_calls(monkeypatch):
    """``macif run`` with the batch replaced by a recorder: what the command would process."""
    calls = []

    def record(paths, outdir, **kwargs):
        calls.append({"paths": list(paths), "outdir": outdir, **kwargs})
        return BatchOutcome()

    monkeypatch.setattr(macif.batch, "run_batch", record)
    return calls


@pytest.fixture
def plot_folder(small_plot, tmp_path):
    folder = tmp_path / "plots"
    folder.mkdir()
    shutil.copy(small_plot, folder / "p.laz")
    (folder / "p_truth.csv").write_text("tree_id,x_m,y_m,dbh_m\n1,0,0,0.3\n")  # simulate's
    return folder


@pytest.mark.parametrize("method", ["foo", "macif2", ""])
def test_unknown_method_is_one_line_before_any_work(plot_folder, tmp_path, batch_calls, method):
    res = CliRunner().invoke(cli, ["run", str(plot_folder), "-o", str(tmp_path / "o"), "--method", method])
    assert res.exit_code == 2
    assert _lines(res) == [
        f"macif: error: Invalid value for '--method': unknown method {method!r}; "
        f"choose one of {', '.join(STEM_METHODS)}"
    ]
    assert batch_calls == [] and not (tmp_path / "o").exists()


@pytest.mark.parametrize(("given", "name"), [("MACiF", "macif"), ("hyper-rlts", "hyper_rlts"), ("LSQ", "lsq")])
def test_method_names_are_normalised(plot_folder, tmp_path, batch_calls, given, name):
    res = CliRunner().invoke(cli, ["run", str(plot_folder), "-o", str(tmp_path / "o"), "--method", given])
    assert res.exit_code == 0, res.output
    assert batch_calls[0]["config"].method == name


def test_stem_lists_each_method_once_and_takes_both_spellings(tmp_path):
    help_text = CliRunner().invoke(cli, ["stem", "--help"]).output
    assert f"[{'|'.join(STEM_METHODS)}]" in help_text and "hyper-rlts]" not in help_text
    bad = CliRunner().invoke(cli, ["stem", str(tmp_path / "none.npy"), "--method", "HYPER-RLTS"])
    assert "'--method'" not in bad.output  # the method passed; the missing file is the error
    assert bad.exit_code == 2 and "file not found" in bad.output


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("stripe_m = 2.0\n", "stripe_m must be two heights"),
        ("macif = 3\n", "[macif] must be a table"),
        ('macif = ["a", "b"]\n', "[macif] must be a table"),
        ('breast_height_m = "abc"\n', "breast_height_m must be a number"),
        ("seed = -1\n", "seed must be an integer >= 0"),
        ("stripe = [0.5, 3.0]\n", "unknown configuration key(s) stripe"),
        ("method = 'nope'\n", "unknown method 'nope'"),
        ("not toml at all [\n", "config file"),
        ("/dev/zero", "larger than 1 MiB"),
    ],
)
def test_bad_config_is_one_line(plot_folder, tmp_path, batch_calls, text, expected):
    path = tmp_path / "c.toml"
    if text == "/dev/zero":
        if not os.path.exists("/dev/zero"):
            pytest.skip("no /dev/zero")
        path = "/dev/zero"
    else:
        path.write_text(text)
    res = CliRunner().invoke(cli, ["run", str(plot_folder), "-o", str(tmp_path / "o"), "--config", str(path)])
    assert res.exit_code == 2
    lines = _lines(res)
    assert len(lines) == 1 and lines[0].startswith("macif: error:") and expected in lines[0], lines
    assert batch_calls == []


def test_config_file_values_win_unless_the_option_is_given(plot_folder, tmp_path, batch_calls):
    config = tmp_path / "c.toml"
    config.write_text('[macif]\nmethod = "lsq"\nseed = 7\nbreast_height_m = 1.4\nstripe_m = [0.5, 3]\n')
    base = ["run", str(plot_folder), "-o", str(tmp_path / "o"), "--config", str(config)]
    assert CliRunner().invoke(cli, base).exit_code == 0
    assert CliRunner().invoke(cli, [*base, "--seed", "0", "--method", "rht", "--stripe", "1", "2"]).exit_code == 0
    from_file, from_options = (call["config"] for call in batch_calls)
    assert (from_file.method, from_file.seed, from_file.breast_height_m, from_file.stripe_m) == (
        "lsq", 7, 1.4, (0.5, 3.0)
    )
    assert (from_options.method, from_options.seed, from_options.stripe_m) == ("rht", 0, (1.0, 2.0))
    assert from_options.breast_height_m == 1.4


def test_the_example_config_is_every_setting():
    from macif.cli.run import load_config
    from macif.pipeline import PlotConfig

    example = Path(__file__).resolve().parents[1] / "docs" / "example-config.toml"
    settings = load_config(str(example))
    commented = re.findall(r"^# (\w+) = ", example.read_text(), flags=re.MULTILINE)  # no TOML null
    assert sorted([*settings, *commented]) == sorted(PlotConfig.__dataclass_fields__)
    assert PlotConfig.from_mapping(settings) == PlotConfig()


@pytest.mark.parametrize(
    "args",
    [
        ["simulate", "plot", "-o", "{file}/x.laz"],
        ["run", "{folder}", "-o", "{file}/out"],
        ["stem", "{folder}/p.laz", "-o", "{file}"],
        ["demo", "-o", "{file}/sub/out"],
    ],
)
def test_an_output_under_a_file_is_refused_before_any_work(plot_folder, tmp_path, batch_calls, args):
    a_file = tmp_path / "afile"
    a_file.write_text("x")
    args = [a.format(file=a_file, folder=plot_folder) for a in args]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2
    lines = _lines(res)
    assert len(lines) == 1 and str(a_file) in lines[0], lines
    assert "is a file, not a folder" in lines[0] or "Directory" in lines[0]
    assert batch_calls == []


def test_a_read_only_output_is_refused_before_any_work(plot_folder, tmp_path, batch_calls, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(stat.S_IRUSR | stat.S_IXUSR)
    if os.access(locked, os.W_OK):  # root writes anyway: stand in for a read-only mount
        import macif.cli._common as common

        def refuse(**_kwargs):
            raise PermissionError(13, "Permission denied")

        monkeypatch.setattr(common.tempfile, "mkdtemp", refuse)
    try:
        res = CliRunner().invoke(cli, ["run", str(plot_folder), "-o", str(locked / "out")])
    finally:
        locked.chmod(stat.S_IRWXU)
    assert res.exit_code == 2
    assert _lines(res) == [
        f"macif: error: Invalid value for '-o' / '--outdir': cannot write to {locked / 'out'}: "
        f"{locked} is not writable (Permission denied); choose another path"
    ]
    assert batch_calls == []


def test_a_folder_run_skips_side_files_with_a_note(plot_folder, tmp_path, batch_calls):
    (plot_folder / "trees.csv").write_text("tree_id\n")  # an earlier run's output in the folder
    res = CliRunner().invoke(cli, ["run", str(plot_folder), "-o", str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    assert [p.name for p in batch_calls[0]["paths"]] == ["p.laz"]
    assert "skipping 2 file(s) that are not clouds: p_truth.csv, trees.csv" in res.output


def test_a_missing_input_is_said_once(tmp_path, batch_calls):
    missing = tmp_path / "nope.laz"
    res = CliRunner().invoke(cli, ["run", str(missing), "-o", str(tmp_path / "o")])
    assert res.exit_code == 2
    assert len(_lines(res)) == 1 and str(missing) in res.output
    assert batch_calls == []


def test_a_missing_outdir_is_a_usage_error(plot_folder, batch_calls):
    """``-o`` is required: one line and exit 2 (click 8.3+ took the option's explicit
    ``default=None`` for a default, and a TypeError escaped from the batch)."""
    res = CliRunner().invoke(cli, ["run", str(plot_folder)])
    assert res.exit_code == 2
    assert _lines(res) == ["macif: error: Missing option '-o' / '--outdir'."]
    assert batch_calls == []


def test_a_failed_input_is_reported_once(tmp_path):
    bad = tmp_path / "bad.laz"
    bad.write_bytes(b"not a laz file")
    res = CliRunner().invoke(cli, ["run", str(bad), "-o", str(tmp_path / "o"), "--workers", "1"])
    assert res.exit_code == 2
    assert sum(str(bad) in line for line in res.output.splitlines()) == 1, res.output


def test_an_unreadable_input_with_workers_ends_with_its_error_alone(tmp_path, small_plot):
    """A truncated LAZ with local workers: the one-line error, then nothing (the workers are
    stopped and their semaphores released before the console script's fast exit; multiprocessing
    used to warn of "leaked semaphore objects" in 2 runs of 3)."""
    import subprocess
    import sys

    import macif

    cut = tmp_path / "cut.laz"
    cut.write_bytes(Path(small_plot).read_bytes()[:200_000])
    src = str(Path(macif.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")])}
    for _ in range(3):
        done = subprocess.run(
            [sys.executable, "-m", "macif", "run", str(cut), "-o", str(tmp_path / "o"),
             "--workers", "2"],
            env=env, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert done.returncode == 2
        assert done.stderr == "", done.stderr
        assert "corrupt or truncated" in done.stdout


def _commands():
    for name in cli.list_commands(None):
        command = cli.get_command(None, name)
        if isinstance(command, click.Group):
            yield from (sub for sub in command.commands.values())
        else:
            yield command


def test_option_names_mean_one_thing_in_every_command():
    seen: dict[str, set[str]] = {}
    for command in _commands():
        for param in command.params:
            if isinstance(param, click.Option) and "-o" in param.opts:
                is_folder = not param.type.file_okay
                assert param.opts == ["-o", "--outdir" if is_folder else "--output"], command.name
            if isinstance(param, click.Option) and param.name in ("workers", "seed", "breast_height", "method"):
                seen.setdefault(param.name, set()).add(f"{param.default}|{param.help}")
    assert all(len(variants) == 1 for variants in seen.values()), seen
    assert "one per CPU core" in next(iter(seen["workers"]))


def test_stripe_option_sets_the_detection_band(plot_folder, tmp_path, batch_calls):
    res = CliRunner().invoke(cli, ["run", str(plot_folder), "-o", str(tmp_path / "o"), "--stripe", "0.5", "3"])
    assert res.exit_code == 0, res.output
    assert batch_calls[0]["config"].stripe_m == (0.5, 3.0)
    bad = CliRunner().invoke(cli, ["run", str(plot_folder), "-o", str(tmp_path / "o"), "--stripe", "1.5", "3"])
    assert bad.exit_code == 2 and "must contain the breast height 1.3 m" in bad.output


def test_outputs_follow_the_umask(tmp_path):
    from macif import _atomic

    previous = os.umask(0o027)
    _atomic._umask.cache_clear()
    try:
        _atomic.atomic_write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(previous)
        _atomic._umask.cache_clear()
    _atomic.atomic_write_text(tmp_path / "b.txt", "x")
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o640
    assert stat.S_IMODE((tmp_path / "b.txt").stat().st_mode) == 0o666 & ~previous


def test_usage_errors_are_one_line_and_no_command_shows_the_help():
    wrong = CliRunner().invoke(cli, ["run", "--no-such-option"])
    assert wrong.exit_code == 2 and _lines(wrong) == ["macif: error: No such option '--no-such-option'."]
    bare = CliRunner().invoke(cli, [])
    assert bare.output.startswith("Usage: ") and "Commands:" in bare.output


@pytest.mark.parametrize(
    ("args", "code", "stream", "text"),
    [
        (["--version"], 0, "stdout", "macif, version"),
        (["run", "--bogus"], 2, "stderr", "macif: error: No such option '--bogus'"),
        (["stem", "/no/such/cloud.laz"], 2, "stderr", "macif: error: file not found"),
    ],
)
@pytest.mark.parametrize("launch", ["console_script", "python -m macif"])
def test_console_script_ends_with_the_commands_code_and_flushed_output(
    args, code, stream, text, launch
):
    """The console script's fast exit (os._exit) keeps the exit code and every line written,
    also when started as ``python -m macif``."""
    import subprocess
    import sys

    import macif

    src = str(Path(macif.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")])}
    script = "import sys; from macif.cli import console_main; sys.argv[0] = 'macif'; console_main()"
    command = ["-c", script] if launch == "console_script" else ["-m", "macif"]
    done = subprocess.run(
        [sys.executable, *command, *args], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == code
    assert text in getattr(done, stream)
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize(("preset", "expected"), [(None, "1 1"), ("3", "3 1")])
def test_the_command_gives_blas_one_thread_before_numpy_loads_unless_told(preset, expected):
    """console_main sets OPENBLAS_NUM_THREADS (and MKL's) before its command imports numpy; a
    value the user set is kept. ``import macif`` alone loads no numpy, so this can hold."""
    import subprocess
    import sys

    import macif

    src = str(Path(macif.__file__).resolve().parents[1])
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    env["PYTHONPATH"] = os.pathsep.join([src, os.environ.get("PYTHONPATH", "")])
    if preset is not None:
        env["OPENBLAS_NUM_THREADS"] = preset
    script = (
        "import os, sys, macif, macif.cli\n"
        "assert 'numpy' not in sys.modules, 'import macif loaded numpy'\n"
        "def command():\n"
        "    import numpy\n"
        "    print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['MKL_NUM_THREADS'])\n"
        "macif.cli.main = command\n"
        "macif.cli.console_main()\n"
    )
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == expected.split()


def test_workers_default_to_the_cores_this_process_may_use(plot_folder, tmp_path, batch_calls,
                                                           monkeypatch):  # fmt: skip
    """A batch job's allocation (its CPU affinity), not the node's core count: 3 of 64 here."""
    import macif.parallel

    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    monkeypatch.setattr(macif.parallel, "usable_cores", lambda: 3)
    res = CliRunner().invoke(cli, ["run", str(plot_folder), "-o", str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    assert batch_calls[-1]["workers"] == 3 and "more than" not in res.output
    res = CliRunner().invoke(cli, ["run", str(plot_folder), "-o", str(tmp_path / "o"), "--workers", "5"])
    assert batch_calls[-1]["workers"] == 5
    assert "--workers 5 is more than the 3 CPU cores this process may use" in res.output
