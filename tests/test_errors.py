"""One error base: every exception class of the package derives from ``FlightstackError``, and the command line
reports one the same way for every subcommand."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import flightstack
from flightstack.cli import main
from flightstack.errors import FlightstackError


def _package_exceptions() -> list[type[BaseException]]:
    found = []
    for info in pkgutil.walk_packages(flightstack.__path__, prefix="flightstack."):
        if info.name.endswith("__main__"):
            continue
        module = importlib.import_module(info.name)
        for _, obj in inspect.getmembers(module, inspect.isclass):
            if issubclass(obj, BaseException) and obj.__module__ == module.__name__:
                found.append(obj)
    return found


def test_every_exception_class_of_the_package_is_a_flightstack_error():
    classes = _package_exceptions()
    names = {cls.__name__ for cls in classes}
    assert {"ConfigError", "EmulatorError", "MavlinkError", "OnboardError", "CampaignError"} <= names
    assert [cls.__name__ for cls in classes if not issubclass(cls, FlightstackError)] == []


def test_the_command_line_reports_an_error_once_with_the_subcommand_and_exit_code_2(tmp_path, capsys):
    missing = tmp_path / "missing.yaml"
    assert main(["bench", "nmpc", "--mission", str(missing)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("flightstack bench nmpc: ") and "missing.yaml" in err and err.count("\n") == 1
    assert main(["replay", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("flightstack replay: ") and "Traceback" not in err
