"""Progress reporting and Ctrl-C handling of a ``reconstruct`` run."""

from __future__ import annotations

import contextlib
import signal
import sys
import time

from ..errors import set_message_guard


class Progress:
    """tqdm when installed, else a plain status line (rewritten in place on a terminal).

    While it is open, every ``regvggt:`` message line (``warn``, ``info``)
    starts on a line of its own: on a terminal tqdm's bar is cleared and
    redrawn around it; elsewhere (a pipe, a log file) the bar's unfinished
    line is ended first.
    """

    def __init__(self, total: int | None, desc: str):
        self.total, self.n, self.t0 = total, 0, time.perf_counter()
        self._last_print = 0.0
        self.tty = sys.stderr.isatty()
        self._open_line = False  # the plain status line was printed without its newline
        self._clean_at = None  # tqdm's last_print_n when its line was last ended for a message
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, dynamic_ncols=True)
        except ImportError:
            self.bar = None
        set_message_guard(self._message_guard)

    @contextlib.contextmanager
    def _message_guard(self):
        """Around one message line: give it a line of its own."""
        if self.bar is not None and self.tty:
            with self.bar.external_write_mode(file=sys.stderr):
                yield
            return
        if self.bar is not None:
            # tqdm redraws with a carriage return and no newline: its line is open once it drew since the last message
            if self._clean_at != self.bar.last_print_n:
                sys.stderr.write("\n")
            yield
            self._clean_at = self.bar.last_print_n
            return
        if self._open_line:
            sys.stderr.write("\n")
            self._open_line = False
        yield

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
        self._open_line = self.tty

    def close(self) -> None:
        set_message_guard(None)
        if self.bar is not None:
            self.bar.close()
        elif self._open_line:
            print(file=sys.stderr)
            self._open_line = False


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
