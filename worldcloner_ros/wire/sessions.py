"""Who is speaking on a stream: sessions (one random id per node process run)."""

from __future__ import annotations

import secrets


def new_session() -> str:
    """A random id for one process run (what ``session`` fields carry)."""
    return secrets.token_hex(8)
