import pytest
from helpers import cladding_materials

from vision.materials import Material


@pytest.fixture
def cladding() -> list[Material]:
    return cladding_materials()
