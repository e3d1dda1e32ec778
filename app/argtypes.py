"""Argument types for the subcommands: a number parsed and range-checked where it enters, with the
one-line message argparse prints ("argument --crf: must be between 0 and 63, got 99")."""
from __future__ import annotations

import argparse
from collections.abc import Callable


def whole(lo: int, hi: int | None = None, what: str = "whole number") -> Callable[[str], int]:
    """An int in [lo, hi] (no upper bound when hi is None); `what` names it when the text is no int."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a {what}: {text!r}") from None
        if value < lo or (hi is not None and value > hi):
            bounds = f">= {lo}" if hi is None else f"between {lo} and {hi}"
            raise argparse.ArgumentTypeError(f"must be {bounds}, got {text}")
        return value
    return parse


def number(lo: float, hi: float) -> Callable[[str], float]:
    """A float in [lo, hi]."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be between {lo:g} and {hi:g}, got {text}")
        return value
    return parse
