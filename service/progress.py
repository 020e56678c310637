"""A small one-line progress bar for terminals (frames, fps, ETA), written to a stream."""

from __future__ import annotations

import time
from typing import TextIO


class Progress:
    """A one-line progress bar (frames, fps, ETA) on a terminal; silent elsewhere."""

    def __init__(self, total: int | None, stream: TextIO, enabled: bool) -> None:
        self.total, self.stream, self.enabled = total, stream, enabled
        self.start = self._last = time.monotonic()
        self.drawn = False

    def update(self, frames: int, *, force: bool = False) -> None:
        now = time.monotonic()
        if not self.enabled or (now - self._last < 0.1 and not force):
            return
        self._last = now
        rate = frames / max(now - self.start, 1e-9)
        if self.total:
            frac = min(frames / self.total, 1.0)
            bar = "#" * int(frac * 24)
            eta = (self.total - frames) / rate if rate > 0 else 0.0
            text = (
                f"[{bar:<24}] {frames}/{self.total} frames {rate:6.1f} fps "
                f"ETA {int(eta) // 60}:{int(eta) % 60:02d}"
            )
        else:
            text = f"{frames} frames {rate:6.1f} fps"
        self.stream.write("\r" + text + "\x1b[K")
        self.stream.flush()
        self.drawn = True

    def close(self, frames: int) -> None:
        if self.drawn:
            self.update(frames, force=True)
            self.stream.write("\n")
            self.stream.flush()
