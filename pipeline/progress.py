"""Progress reporting for long work: a tqdm bar on a terminal, sparse lines elsewhere."""

from __future__ import annotations

import sys
import time


def say(msg: str) -> None:
    """One line of a stage's report, on stderr (stdout stays for data)."""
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


def progress(total: int, desc: str):
    if sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(total=total, desc=f"  {desc}", unit="pair", leave=False, file=sys.stderr)
    return _Lines(total, desc)
