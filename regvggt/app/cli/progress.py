"""Progress reporting and Ctrl-C handling of a ``reconstruct`` run."""

from __future__ import annotations

import signal
import sys
import time


class Progress:
    """tqdm when installed, else a plain status line (rewritten in place on a terminal)."""

    def __init__(self, total: int | None, desc: str):
        self.total, self.n, self.t0 = total, 0, time.perf_counter()
        self._last_print = 0.0
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, dynamic_ncols=True)
        except ImportError:
            self.bar = None
        self.tty = sys.stderr.isatty()

    def update(self, status: str) -> None:
        self.n += 1
        if self.bar is not None:
            self.bar.set_postfix_str(status, refresh=False)
            self.bar.update(1)
            return
        now = time.perf_counter()
        if now - self._last_print < (0.2 if self.tty else 5.0) and self.n != self.total:
            return
        self._last_print = now
        fps = self.n / max(now - self.t0, 1e-9)
        total = f"/{self.total}" if self.total else ""
        line = f"frame {self.n}{total}  {fps:.2f} frames/s  {status}"
        print(("\r" + line) if self.tty else line, end="" if self.tty else "\n", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.tty:
            print(file=sys.stderr)


class DeferSigint:
    """Hold a Ctrl-C that arrives while a frame's outputs are being written, raise it afterwards.

    This keeps a frame all-or-nothing on disk. Outside the main thread it does nothing.
    """

    def __enter__(self):
        self.hit, self.old = False, None
        try:
            self.old = signal.signal(signal.SIGINT, self._handler)
        except ValueError:  # not the main thread
            self.old = None
        return self

    def _handler(self, signum, frame):
        self.hit = True

    def __exit__(self, *exc):
        if self.old is not None:
            signal.signal(signal.SIGINT, self.old)
        if self.hit and exc[0] is None:
            raise KeyboardInterrupt
        return False
