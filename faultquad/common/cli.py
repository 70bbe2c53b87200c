"""Command-line helpers shared by the faultquad CLIs (numpy-free and jax-free, so the export
and inference tools stay light)."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import NoReturn

__all__ = ["ArgumentParser", "comma_floats", "comma_ints"]


class ArgumentParser(argparse.ArgumentParser):
    """`argparse.ArgumentParser` whose usage errors are the one-line error plus a pointer to
    `--help` (exit status 2), not the whole usage block."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\nRun '{self.prog} --help' for the options.\n")


def comma_floats(text: str) -> list[float]:
    """An argparse ``type``: comma-separated finite numbers ("-4,0,2.5"); the error says what
    was expected, and argparse names the option."""
    return _comma_list(text, float, "finite numbers", math.isfinite)


def comma_ints(text: str) -> list[int]:
    """An argparse ``type``: comma-separated integers ("64,256")."""
    return _comma_list(text, int, "integers", lambda _: True)


def _comma_list(
    text: str, kind: Callable[[str], float], what: str, valid: Callable[[float], bool]
) -> list:
    try:
        values = [kind(part) for part in text.split(",")]
    except ValueError:
        values = []
    if not values or not all(valid(v) for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated {what}")
    return values
