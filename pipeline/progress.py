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


class _Lines:
    """Fallback for logs (CI, redirected stderr): one line per 10% or per 30 s."""

    def __init__(self, total, desc):
        self.total = max(total, 1)
        self.desc = desc
        self.n = 0
        self.t0 = time.monotonic()
        self.last_pct = -1
        self.last_t = self.t0

    def update(self, k=1):
        self.n += k
        pct = int(100 * self.n / self.total) // 10 * 10
        now = time.monotonic()
        if pct > self.last_pct or now - self.last_t > 30:
            self.last_pct, self.last_t = pct, now
            print(f"  {self.desc}: {self.n}/{self.total} ({100 * self.n / self.total:.0f}%) "
                  f"{now - self.t0:.1f} s", file=sys.stderr, flush=True)

    def close(self):
        pass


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

        class _Bar(tqdm):
            def close(self):
                if self in _OPEN_BARS:
                    _OPEN_BARS.remove(self)
                super().close()

        bar = _Bar(total=total, desc=f"  {desc}", unit="pair", leave=False, file=sys.stderr)
        _OPEN_BARS.append(bar)
        return bar
    return _Lines(total, desc)
