"""The run secret: the HMAC / keyed-BLAKE3 key every frame of a run is signed with."""

from __future__ import annotations

MIN_SECRET_BYTES = 32
"""Shorter keys are refused: an empty one would let anyone forge, a short one invites guessing."""


def check_secret(secret: bytes, where: str = "run secret") -> bytes:
    if not isinstance(secret, (bytes, bytearray)) or len(secret) < MIN_SECRET_BYTES:
        size = len(secret) if isinstance(secret, (bytes, bytearray)) else type(secret).__name__
        raise ValueError(f"{where}: a run secret must be at least {MIN_SECRET_BYTES} bytes, got {size}")
    return bytes(secret)
