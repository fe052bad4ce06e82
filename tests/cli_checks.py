"""What every CLI test asks of a refused command line (shared by test_cli.py and test_bad_input.py)."""

import importlib
import re

import pytest


def refused(capsys, command: str, argv: list[str], message: str) -> None:
    """``command`` refuses ``argv``: status 2 and one ``error:`` line on stderr matching ``message``."""
    with pytest.raises(SystemExit) as exit_info:
        importlib.import_module(command).main(argv)
    assert exit_info.value.code == 2, (command, argv)
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and re.search(message, err[0]), (command, argv, err)
