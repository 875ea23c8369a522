"""Every command's --help reads like a manual: a summary, an example that can be copied, the options."""

from pathlib import Path

import pytest
from click.testing import CliRunner

from morphoalign.cli import cli

COMMANDS = sorted(cli.commands)


def test_command_list_is_not_truncated():
    result = CliRunner().invoke(cli, ["--help"])
    assert result.exit_code == 0
    listing = result.output.split("Commands:", 1)[1]
    assert "..." not in listing
    for name in COMMANDS:
        assert f"  {name} " in listing


@pytest.mark.parametrize("name", COMMANDS)
def test_help_has_an_unwrapped_example(name):
    result = CliRunner().invoke(cli, [name, "--help"], terminal_width=80)
    assert result.exit_code == 0
    text = result.output
    assert "Example" in text and "Options:" in text
    # The example is printed exactly as written in the docstring, on one line,
    # so that it can be pasted into a shell.
    doc_examples = [ln.strip() for ln in cli.commands[name].help.splitlines()
                    if ln.strip().startswith(f"morphoalign {name} ")]
    assert doc_examples, name
    printed = [ln.strip() for ln in text.splitlines()]
    for example in doc_examples:
        assert example in printed, (name, example)


README = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")


@pytest.mark.parametrize("name", COMMANDS)
def test_readme_lists_every_option(name):
    options = README.split("### Options", 1)[1].split("###", 1)[0]
    entry = next(line for line in options.split("\n- ") if line.startswith(f"`{name} "))
    for param in cli.commands[name].params:
        for flag in param.opts + param.secondary_opts:
            if flag.startswith("--") and flag != "--help":
                assert flag in entry, (name, flag)


def test_readme_states_the_exit_codes_the_commands_use(tmp_path):
    codes = README.split("Exit codes:", 1)[1].split("\n\n", 1)[0]
    for code in ("0 on success", "1 for a problem", "2 for a bad option", "130 when interrupted"):
        assert code in codes
    bad_value = CliRunner().invoke(cli, ["align", str(tmp_path), "--out", str(tmp_path / "o"), "--points", "2"])
    assert bad_value.exit_code == 2
    assert "Two files with\nthe same ID" in README or "Two files with the same ID" in README.replace("\n", " ")


def test_python_dash_m_runs_the_command_line():
    import subprocess
    import sys

    from morphoalign import __version__

    done = subprocess.run([sys.executable, "-m", "morphoalign", "--version"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and __version__ in done.stdout
