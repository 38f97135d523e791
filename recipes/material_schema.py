"""The schema of a materials block (the material dictionary), apart from the rest of :mod:`recipes.schema`.

A command that reads only a material dictionary (``cell detect --materials``) imports this and not the whole
schema of recipes and cell profiles (a tenth of a second of start-up). :mod:`recipes.schema` re-exports it.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, field_validator

from vision.materials import Material

MaterialName = Annotated[
    str, Field(pattern=r"^[A-Za-z0-9_.-]+$", description="Name of a material: letters, digits, _ . -")
]


class MaterialSpec(BaseModel):
    """A rectangular material of the dictionary."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    size: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = Field(
        description="Length, width and thickness in mm (length is the longer side of the top face)."
    )
    tolerance: PositiveFloat = Field(
        5.0,
        description="How far, in mm, a measured length or width may be from the nominal one to match.",
    )
    place_tolerance_mm: PositiveFloat | None = Field(
        None,
        description="How far, in mm, a placed part's position (x, y and its top face's height) may be from the "
        "plan before the run stops in Fault; default: the task's tolerance_mm",
    )
    place_tolerance_deg: PositiveFloat | None = Field(
        None,
        description="How far, in degrees, a placed part's yaw and tilt may be from the plan; default: the task's "
        "tolerance_deg",
    )

    def to_material(self, name: str) -> Material:
        length, width, thickness = self.size
        return Material(name, max(length, width), min(length, width), thickness, self.tolerance)


class MaterialsBlock(BaseModel):
    """A file's ``materials:`` block: the material dictionary by name. Other top-level keys are ignored."""

    model_config = ConfigDict(extra="ignore", allow_inf_nan=False)

    materials: dict[MaterialName, MaterialSpec] = Field(
        description="The material dictionary: name -> size and tolerance."
    )

    @field_validator("materials")
    @classmethod
    def _not_empty(cls, v: dict[str, MaterialSpec]) -> dict[str, MaterialSpec]:
        if not v:
            raise ValueError("the material dictionary is empty")
        return v

    def to_materials(self) -> list[Material]:
        return [spec.to_material(name) for name, spec in self.materials.items()]
