"""The one error type that the CLI turns into a one-line message and a non-zero exit, and the stop a SIGTERM
becomes."""

from __future__ import annotations


class P3BenchError(Exception):
    """A problem the user can fix: ``problem`` says what is wrong, ``fix`` what to do about it.

    :param problem: what went wrong, naming the offending input.
    :param fix: the action that resolves it.
    """

    def __init__(self, problem: str, fix: str = "") -> None:
        self.problem = problem
        self.fix = fix
        super().__init__(f"{problem}" + (f" Fix: {fix}" if fix else ""))


class DatasetError(P3BenchError):
    """A dataset file is missing, malformed, or does not fit its environment."""


class Terminated(KeyboardInterrupt):
    """A SIGTERM (``kill PID``, a job scheduler, a session that ends), raised in the main thread so that it
    unwinds as Ctrl-C does: worker processes are ended, nothing half-written is kept and the run record says
    ``interrupted``. The CLI exits 143 (128 + SIGTERM)."""
