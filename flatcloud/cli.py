"""Kept for old imports: the command line lives in :mod:`flatcloud.commands`."""

from flatcloud.commands import build_parser, main

__all__ = ["build_parser", "main"]
