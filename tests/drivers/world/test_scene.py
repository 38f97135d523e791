import numpy as np
import pytest

from drivers.world.layout import random_pickup_scene
from drivers.world.scene import SceneError, load_scene, scene_from_dict


def test_demo_scene_loads_with_materials_and_board():
    scene = load_scene("drivers/world/scenes/demo_pickup.yaml")
    assert len(scene.boxes) == 7
    assert scene.boxes[0].size == (300.0, 100.0, 20.0)
    assert scene.chessboard is not None and scene.chessboard.pattern == (9, 6)
    assert np.allclose(scene.boxes[5].top_center(), [250, -150, 40])


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"boxes": [{"pose": [0, 0, 0, 0, 0, 0]}]}, "boxes[0]: needs size"),
        ({"boxes": [{"size": [1, 2], "pose": [0] * 6}]}, "boxes[0].size: expected a list of 3 numbers"),
        ({"boxes": [{"material": "x", "pose": [0] * 6}]}, "boxes[0].material: 'x' is not in materials"),
        ({"boxes": [{"size": [1, 2, 3], "pose": [0] * 6, "colour": [1, 2, 3]}]}, "unknown key(s) ['colour']"),
        ({"chessboard": {"pattern": [9, 6], "pose": [0] * 6}}, "chessboard: needs square_mm"),
        ({"tabel": {}}, "unknown key(s) ['tabel']"),
    ],
)
def test_bad_scenes_name_the_entry(data, message):
    with pytest.raises(SceneError) as exc:
        scene_from_dict(data, "s.yaml")
    assert message in str(exc.value) and str(exc.value).startswith("s.yaml: ")


def test_missing_scene_file(tmp_path):
    with pytest.raises(SceneError, match="cannot read scene"):
        load_scene(tmp_path / "nope.yaml")


def test_random_layout_is_seeded_and_parts_do_not_intersect():
    mats = {"long": (300.0, 100.0, 20.0), "short": (200.0, 100.0, 20.0)}
    a = random_pickup_scene(mats, 12, seed=4)
    b = random_pickup_scene(mats, 12, seed=4)
    assert [bx.T_base_box.tolist() for bx in a.boxes] == [bx.T_base_box.tolist() for bx in b.boxes]
    stacked = [bx for bx in a.boxes if bx.T_base_box[2, 3] > 0]
    on_table = [bx for bx in a.boxes if bx.T_base_box[2, 3] == 0]
    assert stacked and len(on_table) >= 6
    import cv2

    rects = [
        (
            (bx.T_base_box[0, 3], bx.T_base_box[1, 3]),
            bx.size[:2],
            np.degrees(np.arctan2(bx.T_base_box[1, 0], bx.T_base_box[0, 0])),
        )
        for bx in on_table
    ]
    for i in range(len(rects)):
        for j in range(i + 1, len(rects)):
            assert cv2.rotatedRectangleIntersection(rects[i], rects[j])[0] == cv2.INTERSECT_NONE
