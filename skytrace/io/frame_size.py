"""What the H.264 encoder (libx264, 4:2:0 chroma) accepts as a frame size."""

from __future__ import annotations

from skytrace.types import SkytraceError

MIN_SIDE_PX = 2


def check_frame_size(width_px: int, height_px: int) -> None:
    """Raise a one-line error unless ``width_px`` x ``height_px`` can be encoded.

    4:2:0 chroma halves both axes, so libx264 needs even sides.
    """
    bad = [
        f"{name} {value}"
        for name, value in (("width", width_px), ("height", height_px))
        if value < MIN_SIDE_PX or value % 2
    ]
    if bad:
        raise SkytraceError(
            f"cannot encode {width_px}x{height_px}: H.264 (4:2:0) needs even sides"
            f" ({', '.join(bad)}); e.g. {_even(width_px)}x{_even(height_px)}"
        )


def _even(n: int) -> int:
    return max(MIN_SIDE_PX, n - n % 2)
