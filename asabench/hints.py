"""'Did you mean' for a mistyped name: the one place every error message gets its suggestion from."""

from __future__ import annotations

import difflib
from typing import Iterable


def near(name: str, valid: Iterable[str], n: int = 1, cutoff: float = 0.6) -> list[str]:
    """Up to ``n`` valid names closest to ``name``, best first: the same name in other case; then
    valid names that the input begins with, longest first ('asappo' means asa, not the closer-spelt
    ppo); then valid names that begin with the input, shortest first; then difflib's closest. The
    prefix rules need two characters: one letter begins too many names to mean any of them."""
    valid = list(valid)
    low = str(name).lower()
    same = [v for v in valid if v.lower() == low]
    typed_longer, typed_shorter = [], []
    if len(low) >= 2:
        typed_longer = sorted((v for v in valid if low.startswith(v.lower()) and v.lower() != low), key=len,
                              reverse=True)
        typed_shorter = sorted((v for v in valid if v.lower().startswith(low) and v.lower() != low), key=len)
    close = difflib.get_close_matches(str(name), valid, n=n, cutoff=cutoff)
    return list(dict.fromkeys(same + typed_longer + typed_shorter + close))[:n]


def did_you_mean(name: str, valid: Iterable[str], n: int = 1, cutoff: float = 0.6) -> str:
    """' (did you mean a, b?)', or '' when nothing is close."""
    got = near(name, valid, n, cutoff)
    return f" (did you mean {', '.join(got)}?)" if got else ""
