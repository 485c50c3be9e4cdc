"""SIGINT and SIGTERM as a request to stop a run at the next chunk boundary.

A run checks ``StopRequest.signum`` between chunks; when a signal has come
it saves a checkpoint, marks its folder ``interrupted`` and raises
``RunInterrupted``. A second SIGINT while the first is pending stops at
once (``KeyboardInterrupt``), leaving the last checkpoint to resume from.
"""

from __future__ import annotations

import signal
import sys
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class RunInterrupted(Exception):
    """A run stopped on a signal after saving a checkpoint; ``exit_code`` is 128 + the signal."""

    def __init__(self, signum: int, out_dir, step: int | None):
        self.signum = signum
        self.out_dir = out_dir
        self.step = step
        name = signal.Signals(signum).name
        saved = f"checkpoint {step} saved" if step is not None else "no checkpoint yet"
        super().__init__(f"stopped by {name}; {saved} in {out_dir}")

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class StopRequest:
    """While entered (in the main thread), SIGINT/SIGTERM set ``signum`` instead of killing."""

    def __init__(self):
        self.signum: int | None = None
        self._previous = {}

    def _handle(self, signum, frame):
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum
        print(f"\n{signal.Signals(signum).name}: stopping after this chunk to save a checkpoint "
              "(Ctrl-C again to stop at once)", file=sys.stderr, flush=True)

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():
            for s in SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc):
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous.clear()
        return False
