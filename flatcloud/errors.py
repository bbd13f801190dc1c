"""Errors every command reports the same way: a message naming the problem, exit code 2."""


class BadInput(ValueError):
    """Something the user gave (a flag, a file) cannot be used; nothing has started."""
