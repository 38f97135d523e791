"""The material dictionary: rectangular materials by absolute size, and matching a measured rectangle.

The paper matched the length-to-width *ratio*, which took a partly seen 300 mm module for a whole
one; here a measured rectangle matches a material only when both its length and its width are
within the material's tolerance of the dictionary's.

>>> mats = [Material("cladding_long", 300, 100, 20, 8), Material("cladding_short", 200, 100, 20, 8)]
>>> match_material(203.1, 98.0, mats).name
'cladding_short'
>>> match_material(250.0, 100.0, mats) is None
True
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Material:
    """A rectangular material: length >= width (the top face), thickness, all in mm.

    ``tolerance_mm`` is how far a measured length or width may be from the nominal one.
    """

    name: str
    length_mm: float
    width_mm: float
    thickness_mm: float
    tolerance_mm: float

    def __post_init__(self) -> None:
        if self.width_mm > self.length_mm:
            length, width = self.width_mm, self.length_mm
            object.__setattr__(self, "length_mm", length)
            object.__setattr__(self, "width_mm", width)

    def size_error_mm(self, length_mm: float, width_mm: float) -> float:
        """The larger of the length and width deviations of a measured rectangle, mm."""
        return max(abs(length_mm - self.length_mm), abs(width_mm - self.width_mm))


def match_material(
    length_mm: float, width_mm: float, materials: Iterable[Material], steps_mm: Sequence[float] = ()
) -> Material | None:
    """The material whose length and width are both within tolerance, the closest one when several are.

    ``steps_mm`` are the height steps measured beside the part's sides (down to what lies next to it).
    When materials of the same footprint differ in thickness (an insulation board and a cement board,
    both 600 x 400), the one whose thickness, or a pile of it, best explains a step is chosen.
    """
    length_mm, width_mm = max(length_mm, width_mm), min(length_mm, width_mm)
    fits = [m for m in materials if m.size_error_mm(length_mm, width_mm) <= m.tolerance_mm]
    if not fits:
        return None

    def thickness_error(m: Material) -> float:
        if not steps_mm:
            return 0.0
        return min(abs(s - max(1, round(s / m.thickness_mm)) * m.thickness_mm) for s in steps_mm)

    return min(fits, key=lambda m: (round(thickness_error(m), 0), m.size_error_mm(length_mm, width_mm)))


def restrict(materials: Sequence[Material], names: Iterable[str]) -> list[Material]:
    """The materials with the given names, in dictionary order; unknown names raise KeyError."""
    wanted = set(names)
    known = {m.name for m in materials}
    unknown = wanted - known
    if unknown:
        raise KeyError(f"unknown material(s) {sorted(unknown)}; known: {sorted(known)}")
    return [m for m in materials if m.name in wanted]
