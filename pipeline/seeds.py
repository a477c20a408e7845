"""Seeds derived from the global seed and names, so results never depend on worker order."""

from __future__ import annotations

import hashlib


def derive_seed(*parts) -> int:
    """A positive 31-bit seed from the global seed and names/indices (order matters)."""
    digest = hashlib.sha256("/".join(map(str, parts)).encode()).digest()
    return int.from_bytes(digest[:4], "little") % (2**31 - 2) + 1
