"""A log file that keeps what progress bars say without every redraw of them.

A progress bar redraws its line with ``\\r`` up to ten times a second; redirected into a file, each redraw stays,
and one sweep cell's log grew to 3.9 MB of bars (session 38). :class:`ProgressLog` writes every ``\\n``-ended line
as it comes, and of a line that is redrawn with ``\\r`` only its latest state, at most once per ``interval``
seconds and when the line ends, so the file still shows progress to ``tail -f`` and the final state of every bar.
"""

from __future__ import annotations

import time
from typing import TextIO


class ProgressLog:
    """A text stream over ``file`` that collapses ``\\r`` redraws (see the module docstring)."""

    def __init__(self, file: TextIO, interval: float = 60.0) -> None:
        self.file, self.interval = file, interval
        self.pending = ""  # the latest state of the line being redrawn, not yet written
        self.last_snapshot = time.monotonic()

    def write(self, text: str) -> int:
        *ended, rest = text.split("\n")
        for piece in ended:
            self.file.write(self._latest(self.pending + piece) + "\n")
            self.pending = ""
        self.pending += rest
        if "\r" in self.pending:
            # keep only the latest state, and a trailing \r: the next write starts a new state
            self.pending = self._latest(self.pending) + ("\r" if self.pending.endswith("\r") else "")
            if time.monotonic() - self.last_snapshot >= self.interval:
                self.file.write(self._latest(self.pending) + "\n")
                self.last_snapshot = time.monotonic()
        return len(text)

    @staticmethod
    def _latest(line: str) -> str:
        """The text a terminal would show of one line: its last non-empty ``\r``-separated state."""
        states = [state for state in line.split("\r") if state]
        return states[-1] if states else ""

    def flush(self) -> None:
        self.file.flush()

    def close(self) -> None:
        """Write the last state of an unfinished line, then flush."""
        if self._latest(self.pending):
            self.file.write(self._latest(self.pending) + "\n")
            self.pending = ""
        self.flush()

    def isatty(self) -> bool:
        return False

    def __getattr__(self, name: str) -> object:
        # the rest of a text stream (encoding, errors, ...) is the file's: progress bars ask for its encoding
        return getattr(self.file, name)
