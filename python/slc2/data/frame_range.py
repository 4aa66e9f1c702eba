"""A frame range ``"A:B"`` of a sequence (``slc2 run --frames``, ``slc2 convert --frames``, a sweep's
``frames:``): frames ``A`` to ``B - 1`` by index, either side may be empty (``":300"``, ``"100:"``)."""

from __future__ import annotations

__all__ = ["parse_frame_range"]


def parse_frame_range(text: str | None) -> tuple[int, int | None]:
    """``"A:B"`` -> ``(A, B)``, ``B`` None for an open end; None -> ``(0, None)`` (the whole sequence).

    Raises:
        ValueError: not two integers around one colon, or not ``0 <= A < B`` (the message says which).
    """
    if text is None:
        return 0, None
    parts = str(text).split(":")
    if len(parts) != 2:
        raise ValueError(f"expected A:B (e.g. 0:300), got {text!r}")
    try:
        a = int(parts[0]) if parts[0].strip() else 0
        b = int(parts[1]) if parts[1].strip() else None
    except ValueError:
        raise ValueError(f"expected integers A:B (e.g. 0:300), got {text!r}") from None
    if a < 0 or (b is not None and b <= a):
        raise ValueError(f"need 0 <= A < B, got {text!r}")
    return a, b
