"""Progress reporting for long work: a tqdm bar on a terminal, sparse lines elsewhere."""

from __future__ import annotations

import os
import sys
import time

_OPEN_BARS: list = []  # tqdm bars on screen: a line said meanwhile goes above them


def _quiet() -> bool:
    return os.environ.get("PIPELINE_QUIET") == "1"


def say(msg: str) -> None:
    """One line of a stage's report, on stderr (stdout stays for data), never glued to a bar."""
    if _quiet():
        return
    if _OPEN_BARS:
        from tqdm import tqdm

        tqdm.write(msg, file=sys.stderr)
        return
    print(msg, file=sys.stderr, flush=True)


def decimals(value: float, places: int) -> int:
    """The decimals :func:`fixed` prints ``value`` with: ``places``, or more where that
    would leave fewer than 3 significant digits."""
    import math

    v = abs(float(value))
    if not math.isfinite(v) or v == 0:
        return places
    return max(places, 2 - math.floor(math.log10(v)))


def fixed(value: float, places: int) -> str:
    """``value`` with ``places`` decimals, or as many more as keep 3 significant digits: an
    environment in micrometres (lengths of 0.002) reads ``0.00233``, not ``0.002``, while
    one in metres or millimetres reads as with ``places``."""
    return f"{float(value):.{decimals(value, places)}f}"


HEARTBEAT_S = 10.0  # without a terminal: a line at least this often, progress or not


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class _Lines:
    """For logs (CI, redirected stderr): a line at once, then one per 10% and at least every
    ``HEARTBEAT_S`` seconds, with the elapsed time and an estimate of what is left, so a slow
    run can be told from a hung one."""

    def __init__(self, total, desc, unit="pair"):
        import os
        import threading

        self.total = max(total, 1)
        self.desc = desc
        self.unit = unit
        self.n = 0
        self.t0 = time.monotonic()
        self.last_pct = 0
        self.last_t = self.t0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.every = float(os.environ.get("PIPELINE_PROGRESS_S", HEARTBEAT_S))
        self._line()
        self._beat = threading.Thread(target=self._heartbeat, daemon=True)
        self._beat.start()

    def _line(self):
        now = time.monotonic()
        elapsed = now - self.t0
        if self.n:
            left = f"about {_duration(elapsed / self.n * (self.total - self.n))} left"
        else:
            left = "no estimate before the first chunk finishes"
        print(f"  {self.desc}: {self.n}/{self.total} {self.unit}s ({100 * self.n / self.total:.0f}%), "
              f"{_duration(elapsed)} elapsed, {left}", file=sys.stderr, flush=True)
        self.last_t = now

    def _heartbeat(self):
        while not self._stop.wait(min(1.0, self.every)):
            with self._lock:
                if time.monotonic() - self.last_t >= self.every and self.n < self.total:
                    self._line()

    def update(self, k=1):
        with self._lock:
            self.n += k
            pct = int(100 * self.n / self.total) // 10 * 10
            if pct > self.last_pct or time.monotonic() - self.last_t >= self.every:
                self.last_pct = pct
                self._line()

    def close(self):
        self._stop.set()


class _Silent:
    def update(self, k=1):
        pass

    def close(self):
        pass


def progress(total: int, desc: str):
    if _quiet():
        return _Silent()
    if sys.stderr.isatty():
        from tqdm import tqdm

        import threading

        class _Bar(tqdm):
            """Redrawn every second even without progress, so its clock never stops."""

            def tick(self):
                while not self._stopped.wait(1.0):
                    self.refresh()

            def close(self):
                self._stopped.set()
                if self in _OPEN_BARS:
                    _OPEN_BARS.remove(self)
                super().close()

        bar = _Bar(total=total, desc=f"  {desc}", unit="pair", leave=False, file=sys.stderr)
        bar._stopped = threading.Event()
        threading.Thread(target=bar.tick, daemon=True).start()
        _OPEN_BARS.append(bar)
        return bar
    return _Lines(total, desc)
