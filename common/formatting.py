"""How the tools print the figures several of them show (one wording everywhere)."""

from __future__ import annotations

# Past this an eq. 83 lifetime says nothing more than "barely used": the longest endurance of any source
# configuration is ≈ 21 h (README, battery + FC), and the power manager's estimate grows without bound
# as the load it divides by goes to zero.
LIFETIME_SHOWN_MAX_H = 1000.0


def lifetime(hours: float | None) -> str:
    """``2.91 h``, ``> 1000 h (the packs are barely used)`` or ``–`` (no estimate yet)."""
    if hours is None:
        return "–"
    if hours >= LIFETIME_SHOWN_MAX_H:
        return f"> {LIFETIME_SHOWN_MAX_H:.0f} h (the packs are barely used)"
    return f"{hours:.2f} h"
