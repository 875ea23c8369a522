"""Every command's --help reads like a manual: a summary, an example that can be copied, the options."""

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
