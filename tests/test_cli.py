"""`swervenav`: every subcommand module services/cli.py lists exists, imports and adds its
subcommands; none is skipped quietly."""

from __future__ import annotations

import argparse
import importlib

import pytest

from services import cli


@pytest.mark.parametrize("name", cli.SUBCOMMANDS)
def test_every_listed_subcommand_module_imports_and_adds_a_subcommand(name):
    module = importlib.import_module(name)
    sub = argparse.ArgumentParser().add_subparsers()
    module.add_parser(sub)
    assert sub.choices, f"{name}.add_parser added no subcommand"


def test_the_command_has_the_subcommands_of_every_listed_module():
    sub = next(a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert {"fuzzy", "bench", "scenario", "train", "ablation", "eval", "up", "down", "compose", "token"} <= set(sub.choices)
