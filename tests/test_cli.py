import subprocess
import sys

import pytest

from bfm.cli import _registry, main


def _commands():
    """(argv prefix, function) of every command: single commands and those of each group."""
    for group, commands in _registry().items():
        if callable(commands):
            yield [group], commands
        else:
            yield from (([group, name], fn) for name, fn in commands.items())


def test_every_subcommand_has_help(capsys):
    for args, _ in _commands():
        with pytest.raises(SystemExit) as exc:
            main([*args, "--help"])
        assert exc.value.code == 0
        assert "usage" in capsys.readouterr().out.lower()


def test_top_level_help_lists_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "bfm motions show" in out and "bfm assets fetch" in out


def test_motions_list_and_show(assets, capsys):
    assert main(["motions", "list"]) == 0
    assert "18 clips" in capsys.readouterr().out
    assert main(["motions", "show", "idle_turn_360_001__A047"]) == 0
    assert "duration_s" in capsys.readouterr().out


def test_unknown_clip_is_a_clear_error(assets, capsys):
    assert main(["motions", "show", "no_such_clip"]) == 1
    assert "no clip named 'no_such_clip'" in capsys.readouterr().err


def test_demo_runs_as_a_process(assets):
    out = subprocess.run([sys.executable, "-m", "bfm.cli", "demo", "track", "--seconds", "1", "--num-envs", "2"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "world-steps" in out.stdout


def test_no_two_options_share_one_description():
    """tyro reads a field's description from the comment above it; a field without one used to take the
    block above its neighbour (``--config.max-iterations`` showed the mirror-clips text)."""
    import warnings

    import tyro

    for _, fn in _commands():
        seen = {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # get_parser: still the way to the actions
            parser = tyro.extras.get_parser(fn)
        for action in parser._actions:
            text = (action.help or "").split("(default")[0].strip()
            if len(text) < 40 or not action.option_strings:
                continue
            option = action.option_strings[0]
            assert text not in seen, f"{fn.__name__}: {option} repeats the description of {seen[text]}"
            seen[text] = option
