"""The rbus command line: every subcommand has --help; user errors are one line with exit status 2."""

from __future__ import annotations

import subprocess
import sys

import pytest

from pipeline import cli
from pipeline.cli import build_parser, main


def _subcommands():
    parser = build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return sorted(action.choices)


def test_every_subcommand_has_help(capsys):
    names = _subcommands()
    assert {"bench", "view"} <= set(names)
    for name in names:
        with pytest.raises(SystemExit) as exit_:
            main([name, "--help"])
        assert exit_.value.code == 0
        assert "usage: rbus " + name in capsys.readouterr().out


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "pipeline.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "COMMAND" in out.stdout


def test_view_without_recording_is_a_clear_error(tmp_path, capsys):
    assert main(["view", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_view_without_display_says_how(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    (tmp_path / "run.rrd").write_bytes(b"RRF2\x00\x29\x00\x00")   # a recording's header
    assert main(["view", str(tmp_path)]) == 0
    assert "rerun run.rrd" in capsys.readouterr().out


def test_bench_lists_and_refuses_unknown(capsys):
    assert main(["bench", "--list"]) == 0
    assert main(["bench", "no-such-benchmark"]) == 2


def test_help_lists_commands_without_importing_them():
    code = ("import sys; from pipeline.cli import main\n"
            "try: main(['--help'])\nexcept SystemExit: pass\n"
            "print(sorted(m for m in sys.modules if m.startswith(('pipeline.commands.', 'acquisition', 'numpy'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "register-montecarlo" in out.stdout
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_a_broken_command_module_breaks_only_itself(tmp_path, monkeypatch, capsys):
    package = tmp_path / "fake_commands"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "good.py").write_text('HELP = "works"\ndef add_arguments(p):\n    p.add_argument("x")\n'
                                     'def run(args):\n    print("ran", args.x)\n')
    (package / "broken.py").write_text('HELP = "fails to import"\nimport no_such_module_anywhere\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(cli, "COMMANDS_PACKAGE", "fake_commands")
    assert main(["good", "7"]) == 0
    assert "ran 7" in capsys.readouterr().out
    assert main(["broken"]) == 1
    err = capsys.readouterr().err
    assert "fake_commands.broken failed to import" in err and "no_such_module_anywhere" in err
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "fails to import" in capsys.readouterr().out


def test_an_out_path_the_file_system_refuses_is_a_clear_error(tmp_path, capsys):
    """A file where --out wants a folder (or a folder where it wants a file) is one line naming the path
    and the fix, exit status 2; it was a FileExistsError / IsADirectoryError traceback from pathlib."""
    in_the_way = tmp_path / "in_the_way"
    in_the_way.write_text("")
    assert main(["run", "--config", str(cli.Path(__file__).parents[1] / "data/configs/golden.toml"),
                 "--out", str(in_the_way)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rbus run: error: ") and str(in_the_way) in err and "pass another --out" in err
    assert "\n" not in err and "Traceback" not in err
    folder = tmp_path / "folder.mha"
    folder.mkdir()
    error = cli.path_error_message(IsADirectoryError(21, "Is a directory", str(folder)))
    assert str(folder) in error and "remove the folder" in error
    error = cli.path_error_message(PermissionError(13, "Permission denied", "/x/y"))
    assert error.startswith("/x/y: Permission denied;") and "change its permissions" in error


def test_view_refuses_a_file_that_is_not_a_recording(tmp_path, capsys):
    """Rerun's viewer opens an empty or foreign .rrd without a word and shows nothing: refused with why."""
    import rerun as rr
    real = tmp_path / "real.rrd"
    recording = rr.RecordingStream("rbus-test")
    recording.save(str(real))
    recording.log("x", rr.Scalars(1.0))
    recording.flush()
    recording.disconnect()
    from pipeline.commands.view import check_recording
    check_recording(real)
    (tmp_path / "run.rrd").write_bytes(b"")
    assert main(["view", str(tmp_path)]) == 2
    assert "run.rrd is empty" in capsys.readouterr().err
    (tmp_path / "notes.rrd").write_text("not a recording\n")
    assert main(["view", str(tmp_path / "notes.rrd"), "--web"]) == 2
    assert "is not a Rerun recording (it starts with b'not '" in capsys.readouterr().err
