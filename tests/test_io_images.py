"""drrreg.io.images: the target files of a view, read as drrreg.objectives.make_target takes them."""

import cv2
import numpy as np
import pytest

from drrreg.errors import InputError
from drrreg.fluoroscope import PerspectiveFluoroscope
from drrreg.io.images import TARGET_KINDS, read_target_file, read_view_targets, write_outline_csv
from drrreg.io.scene import View

FLUORO = PerspectiveFluoroscope(1000.0, 0.5, (8, 6))


@pytest.fixture
def files(tmp_path):
    mask = np.zeros((6, 8), np.uint8)
    mask[1:4, 2:6] = 255
    cv2.imwrite(str(tmp_path / "mask.png"), mask)
    roi = np.zeros((6, 8), np.uint8)
    roi[:, :5] = 1
    np.save(tmp_path / "roi.npy", roi)
    grey = np.arange(48, dtype=np.uint16).reshape(6, 8) * 1000
    cv2.imwrite(str(tmp_path / "grey.png"), grey)
    write_outline_csv(tmp_path / "outline.csv", [[1.5, 0.5], [5.5, 0.5], [3.5, 4.0]])
    return tmp_path, mask, roi, grey


def test_each_kind_reads_as_its_make_target_argument(files):
    folder, mask, _, grey = files
    soft = read_target_file("soft_mask", folder / "mask.png")
    assert list(soft) == ["mask"] and soft["mask"].dtype == np.float32
    np.testing.assert_array_equal(soft["mask"], mask / 255.0)
    np.testing.assert_array_equal(read_target_file("mask", folder / "mask.png")["mask"], mask > 0)
    np.testing.assert_array_equal(read_target_file("image", folder / "grey.png")["image"], grey)
    np.testing.assert_array_equal(read_target_file("contour", folder / "outline.csv")["outline"],
                                  [[1.5, 0.5], [5.5, 0.5], [3.5, 4.0]])
    assert set(TARGET_KINDS) == {"mask", "soft_mask", "contour", "image"}
    with pytest.raises(InputError, match="unknown target file kind 'png'"):
        read_target_file("png", folder / "mask.png")


def test_a_views_target_and_roi(files):
    folder, mask, roi, grey = files
    data = read_view_targets(View("A", FLUORO, mask=folder / "mask.png", roi=folder / "roi.npy"))
    assert sorted(data) == ["mask", "roi"]
    np.testing.assert_array_equal(data["mask"], mask > 0)
    np.testing.assert_array_equal(data["roi"], roi > 0)
    data = read_view_targets(View("A", FLUORO, image=folder / "grey.png"))
    assert sorted(data) == ["image", "roi"] and data["roi"] is None
    np.testing.assert_array_equal(data["image"], grey)
    assert sorted(read_view_targets(View("A", FLUORO, contour=folder / "outline.csv"))) == ["outline", "roi"]
    with pytest.raises(InputError, match="no target: give 'image', 'mask' or 'contour'"):
        read_view_targets(View("A", FLUORO, roi=folder / "roi.npy"))
    with pytest.raises(FileNotFoundError):
        read_view_targets(View("A", FLUORO, mask=folder / "missing.png"))
