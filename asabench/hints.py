"""'Did you mean' for a mistyped name: the one place every error message gets its suggestion from."""

from __future__ import annotations

import difflib
from typing import Iterable


def near(name: str, valid: Iterable[str], n: int = 1, cutoff: float = 0.6) -> list[str]:
    """Up to ``n`` valid names closest to ``name``. A valid name that the input begins with, or
    that begins with the input, comes first: 'asappo' means asa, not the closer-spelt ppo."""
    valid = list(valid)
    low = str(name).lower()
    prefixed = sorted((v for v in valid if low.startswith(v.lower()) or v.lower().startswith(low)),
                      key=lambda v: -len(v))
    close = difflib.get_close_matches(str(name), valid, n=n, cutoff=cutoff)
    return list(dict.fromkeys(prefixed + close))[:n]


def did_you_mean(name: str, valid: Iterable[str], n: int = 1, cutoff: float = 0.6) -> str:
    """' (did you mean a, b?)', or '' when nothing is close."""
    got = near(name, valid, n, cutoff)
    return f" (did you mean {', '.join(got)}?)" if got else ""
