import numpy as np
import pytest

from vision.errors import FrameError, NoValidDepth
from vision.frame import Frame


def make(h=6, w=8):
    rng = np.random.default_rng(0)
    return dict(
        depth_mm=rng.uniform(300, 900, (h, w)).astype(np.float32),
        color=rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
        K=np.array([[500.0, 0, w / 2], [0, 500.0, h / 2], [0, 0, 1]]),
        T_base_cam=np.eye(4),
    )


def test_round_trip_keeps_arrays_and_optional_keys(tmp_path):
    f = Frame(**make(), timestamp=12.5, serial="123456789012", frame_number=7, dist=np.zeros(5))
    f.extra["note"] = np.arange(3)
    path = f.save(tmp_path / "f.npz")
    g = Frame.load(path)
    assert np.array_equal(g.depth_mm, f.depth_mm) and g.depth_mm.dtype == np.float32
    assert np.array_equal(g.color, f.color)
    assert np.array_equal(g.K, f.K) and np.array_equal(g.T_base_cam, f.T_base_cam)
    assert (g.timestamp, g.serial, g.frame_number) == (12.5, "123456789012", 7)
    assert np.array_equal(g.extra["note"], np.arange(3))
    with np.load(path) as data:
        assert {"depth_mm", "color", "K", "T_base_cam"} <= set(data.files)


def test_a_plain_npz_with_the_four_keys_is_a_frame(tmp_path):
    np.savez(tmp_path / "mine.npz", **make())
    assert Frame.load(tmp_path / "mine.npz").shape == (6, 8)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda a: a.pop("K"), "missing key 'K'"),
        (lambda a: a.update(depth_mm=a["depth_mm"].astype(np.uint16)), "depth_mm must be float32"),
        (lambda a: a.update(color=a["color"][..., :2]), "color must be uint8 of shape (6, 8, 3)"),
        (lambda a: a.update(color=a["color"].astype(np.float32)), "color must be uint8"),
        (lambda a: a.update(K=np.eye(4)), "K must be a finite float 3x3"),
        (lambda a: a.update(T_base_cam=np.diag([2.0, 1, 1, 1])), "T_base_cam is not a rigid transform"),
        (lambda a: a["depth_mm"].__setitem__((0, 0), np.nan), "NaN"),
        (lambda a: a["depth_mm"].__setitem__((0, 0), -1.0), "negative"),
    ],
)
def test_contract_violations_name_the_problem_and_the_file(tmp_path, change, message):
    arrays = make()
    change(arrays)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(FrameError) as exc:
        Frame.load(tmp_path / "bad.npz")
    assert message in str(exc.value)
    assert str(tmp_path / "bad.npz") in str(exc.value)


def test_unreadable_files(tmp_path):
    with pytest.raises(FrameError, match="no such file"):
        Frame.load(tmp_path / "absent.npz")
    (tmp_path / "text.npz").write_text("not a zip")
    with pytest.raises(FrameError, match=r"not a readable \.npz"):
        Frame.load(tmp_path / "text.npz")


def test_frame_without_depth_is_refused_where_depth_is_needed():
    arrays = make()
    arrays["depth_mm"][:] = 0
    f = Frame(**arrays)
    with pytest.raises(NoValidDepth):
        f.require_depth()
