"""A small progress printer on stderr (no dependency): a redrawn line on a terminal, a line
every 10 % otherwise (logs, CI)."""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, total: int, label: str, *, enabled: bool = True, stream=None):
        self.total = max(int(total), 1)
        self.label = label
        self.count = 0
        self.enabled = enabled
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.start = time.perf_counter()
        self._last_draw = 0.0
        self._last_decile = -1

    def update(self, n: int = 1, note: str = "") -> None:
        self.count = min(self.count + n, self.total)
        if not self.enabled:
            return
        now = time.perf_counter()
        done = self.count == self.total
        if self.tty:
            if done or now - self._last_draw > 0.2:
                self._last_draw = now
                self.stream.write("\r" + self._line(now, note) + "\033[K")
                self.stream.flush()
        else:
            decile = 10 * self.count // self.total
            if decile != self._last_decile:
                self._last_decile = decile
                self.stream.write(self._line(now, note) + "\n")
                self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()

    def _line(self, now: float, note: str) -> str:
        width = 24
        filled = width * self.count // self.total
        elapsed = now - self.start
        eta = elapsed / self.count * (self.total - self.count) if self.count else float("nan")
        text = (f"{self.label} [{'#' * filled}{'.' * (width - filled)}] {self.count}/{self.total}"
                f" {elapsed:6.1f}s eta {eta:5.0f}s")
        return f"{text} {note}" if note else text

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
