"""`armtrack calibrate ...` subcommands (registered through the armtrack.commands entry point)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    pass
