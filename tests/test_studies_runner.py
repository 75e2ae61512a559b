"""`python -m studies [NAME [args]]`: the one runner of the studies lists them, names the unknown one, runs the rest."""

from __future__ import annotations

import importlib
import inspect
import subprocess
import sys

import pytest

from studies import STUDY_MODULES
from studies.__main__ import main


def test_without_a_name_it_lists_every_study(capsys):
    assert main([]) == 0
    listed = capsys.readouterr().out
    assert all(f"  {name} " in listed for name in STUDY_MODULES), listed


def test_an_unknown_name_is_one_error_naming_the_studies(capsys):
    assert main(["delay"]) == 2
    err = capsys.readouterr().err
    assert "unknown study 'delay'" in err and all(name in err for name in STUDY_MODULES), err
    assert "Traceback" not in err


@pytest.mark.parametrize("name", list(STUDY_MODULES))
def test_every_study_has_its_own_argparse_main(name):
    entry = importlib.import_module(STUDY_MODULES[name][0]).main
    assert list(inspect.signature(entry).parameters) == ["argv"], f"{name}: main(argv) runs it from the runner"


def test_the_runner_passes_the_arguments_on_and_names_the_study_in_its_usage():
    result = subprocess.run([sys.executable, "-m", "studies", "bundle_chunk", "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("usage: python -m studies bundle_chunk"), result.stdout
