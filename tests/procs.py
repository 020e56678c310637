"""A child process whose output is pumped by a thread, for the tests' subprocess rigs
(:class:`loopback.ServiceProcess`, :class:`netsim.Proc`). Standard library only."""

from __future__ import annotations

import queue
import subprocess
import threading
from collections.abc import Sequence
from typing import Any


class PumpedProcess:
    """``argv`` in a subprocess, stdout and stderr together pumped into :attr:`lines` (a
    queue; None at EOF) and kept in :attr:`output`, so the pipe never fills.

    ``popen``: further :class:`subprocess.Popen` arguments (``env``, ``stdin``,
    ``start_new_session``, ``preexec_fn``, ...).
    """

    def __init__(self, argv: Sequence[str], *, name: str = "", **popen: Any) -> None:
        self.proc = subprocess.Popen(
            list(argv), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **popen
        )
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._pump, daemon=True, name=f"pump-{name}").start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.output.append(line)
            self.lines.put(line)
        self.lines.put(None)

    @property
    def pid(self) -> int:
        return self.proc.pid
