"""Length units: the one place that knows metres, centimetres and millimetres."""

UNIT_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001}  # metres per unit

# a plausible human (child to tall adult, standing, lying or sitting) is this tall, in m
HUMAN_EXTENT_M = (0.5, 2.5)


def detect_units(extent: float) -> str | None:
    """The unit in which a body whose largest extent is `extent` is human-sized.

    Parameters
    ----------
    extent : float
      largest side of the body's bounding box, in the file's units

    Returns
    -------
    units : str or None
      'm', 'cm' or 'mm', or None when no unit makes it a plausible human
    """
    lo, hi = HUMAN_EXTENT_M
    for units, scale in UNIT_SCALE.items():
        if lo <= extent * scale <= hi:
            return units
    return None
