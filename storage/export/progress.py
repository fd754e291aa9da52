"""A progress bar for the command line."""

from __future__ import annotations

import sys
import time


class Progress:
    """A progress bar on stderr: redrawn in place on a terminal, a line per tenth otherwise."""

    def __init__(self, total: int, *, enabled: bool = True, stream=None, label: str = "export"):
        self.total, self.enabled, self.label = max(total, 0), enabled, label
        self.stream = stream or sys.stderr
        self.done = 0
        self.started = time.monotonic()
        self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_tenth = -1

    def update(self, done: int, note: str = "") -> None:
        self.done = done
        if not self.enabled:
            return
        frac = done / self.total if self.total else 1.0
        elapsed = time.monotonic() - self.started
        if self._tty:
            width = 30
            bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
            self.stream.write(
                f"\r{self.label} [{bar}] {done}/{self.total} samples "
                f"{elapsed:5.1f} s {note[:40]:<40}"
            )
            self.stream.flush()
        elif int(frac * 10) > self._last_tenth:
            self._last_tenth = int(frac * 10)
            self.stream.write(f"{self.label}: {done}/{self.total} samples ({elapsed:.1f} s)\n")
            self.stream.flush()

    def close(self) -> None:
        if self.enabled and self._tty:
            self.stream.write("\n")
            self.stream.flush()
