"""The pydantic schema of what people write: the materials block (later: recipes and cell profiles).

Lengths in mm. Every model forbids unknown keys, so a misspelt field is an error, not a silent default.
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

    model_config = ConfigDict(extra="forbid")

    size: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = Field(
        description="Length, width and thickness in mm (length is the longer side of the top face)."
    )
    tolerance: PositiveFloat = Field(
        5.0,
        description="How far, in mm, a measured length or width may be from the nominal one to match.",
    )

    def to_material(self, name: str) -> Material:
        length, width, thickness = self.size
        return Material(name, max(length, width), min(length, width), thickness, self.tolerance)


class MaterialsBlock(BaseModel):
    """A file's ``materials:`` block: the material dictionary by name. Other top-level keys are ignored."""

    model_config = ConfigDict(extra="ignore")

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
