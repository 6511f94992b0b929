"""Fault injection: hostile but realistic inputs, run as a user runs them, and what is left on disk.

Each case runs the command line (``drrreg.cli.main`` in this process, or
``python -m drrreg`` in a fresh one where a process boundary matters: memory
use, a broken GL driver) and asserts exit status 2, one ``drrreg: error:`` line
that names the file and key and says what to fix, and the file system
afterwards: no output written, earlier outputs untouched, no temporary file.

Covered here:

- ``segment``: outputs checked before any work (a ``--mask`` whose folder is a
  file, an unknown ``--mask`` or ``--overlay`` type naming the supported
  ones), a uniform (all-black) ROI for every method, an empty ROI mask, an earlier outline left
  byte for byte, the mask written atomically and read back;
- images refused from their header before decoding: a 500 KB PNG of
  13000 x 13000 RGB, a sparse TIFF of 20000 x 20000, a TIFF stack past the
  voxel limit (a 512^3 CT passes), with the peak memory of the process;
- a mask drawn in an alpha channel: read from the alpha, with a warning;
- corrupt STL files (random bytes, truncated binary, empty, cut ASCII);
- search ranges written as ``[20, -20]``, ``{"min", "max"}`` or a string, in
  scene and sequence files, and optimizer keys, named as written; an all-zero objective;
- non-UTF-8 scene, sequence, manifest, Autoscoper trial, outline, calibration, track and study CSV files;
- `render` that fails at a later view (nothing written);
- a target of the wrong size (no Python call suggested), an EGL driver failure;
- ``calibrate dlt`` of a poor fit (RMS, principal point outside the image) warns with the figures.

- ``register`` into a folder that is a file: refused before the registration;
  ``--seed`` / ``--max-evals`` checked under their option names;
- every subcommand refuses an output that is one of its inputs (the same path, a
  symbolic or a hard link; the files a scene or sequence names; an input inside
  an output folder that would be overwritten), a read-only output, a dangling
  output link, a FIFO output, before any work;
- view and bone names that would put files outside the output folder (``../../evil``);
- resumes of outputs made from other inputs: ``batch`` registers again a scene whose settings, start or mesh
  changed, ``track`` refuses a CSV of a sequence whose SID or mesh changed;
- ``render --poses`` removes the temporary folders a killed run left (not those of a live run);
- malformed YAML scenes (syntax, tabs, ``!!python`` tags, aliases, an alias bomb) named by line, at once;
- settings of absurd magnitude (1e308, 1e-308) named by key; ``evaluate`` of one bone against another's truth;
- ``import-autoscoper`` of a missing or unreadable volume, and ``--initial-tra`` in cm, by columns, of two volumes;
- rigs whose views look along one line (``rig`` refuses them, scenes warn);
- ``export-tra`` of a register result (one bone, or ``--bone`` of several) as one frame;
- numpy values in messages as plain numbers (an NRRD's sizes, the argument checks);
- a batch entry that fails in nlopt (its exception holds a SWIG object): its cause, not a pickling error;
- a CT whose bone fills 0.5% of its voxels: rendered without a mesh, scored with its own surface.

Elsewhere: symbolic links, FIFOs, folders, read-only folders, unique temporary
files and two writers (tests/test_io_files.py); string / negative seeds and
restarts, a negative objective weight (``{"iou": -1}``), misspelt sections,
deep-nested JSON, a target of the wrong size through ``register``
(tests/test_cli.py); two ``track`` writers and duplicated rows
(tests/test_track.py); workers of a killed batch, a second batch into a
folder in use, colliding output names (tests/test_batch.py); a second study
in a folder in use (tests/test_study.py); a GL context that dies twice
(tests/test_render.py); property tests of scene, sequence and tracking values
(tests/test_fuzz_scenes.py).
"""

import json
import logging
import os
import stat
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
import trimesh

from drrreg import study
from drrreg.calibration import calibration_cage
from drrreg.checks import MAX_IMAGE_PIXELS
from drrreg.cli import main
from drrreg.errors import InputError
from drrreg.fluoroscope import PerspectiveFluoroscope, biplane, world_from_source_looking_at
from drrreg.io.files import write_json
from drrreg.io.images import read_image, read_mask, read_outline_csv
from drrreg.io.scene import load_scene, scene_dict
from drrreg.io.volumes import MAX_VOLUME_VOXELS, read_volume, read_volume_values
from drrreg.mesh import load_mesh
from drrreg.pose import geodesic_angle_deg, world_from_mesh
from drrreg.synthetic import write_case, write_synthetic_sequence

ROOT = Path(__file__).resolve().parents[1]
LATIN1 = "Gelenkfl\xe4che".encode("latin-1")  # a name saved by an editor in Latin-1


def fails(args, capsys, *fragments, absent=()):
    """Run the CLI: exit 2, one error line holding every fragment and none of `absent`; the message."""
    capsys.readouterr()
    assert main([str(a) for a in args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("drrreg: error: ") and "Traceback" not in err, err
    for fragment in fragments:
        assert str(fragment) in err, err
    for fragment in absent:
        assert fragment not in err, err
    return err


def leftovers(folder: Path) -> list:
    """Temporary files a writer left in `folder`."""
    return sorted(p.name for p in folder.rglob(".*.tmp"))


def run_cli(*args, env=None):
    """``python -m drrreg ARGS`` in a fresh process: (exit status, stderr, peak resident memory in MB)."""
    probe = ("import resource, subprocess, sys; p = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
             "sys.stderr.write(p.stderr); "
             "print(p.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)")
    proc = subprocess.run([sys.executable, "-c", probe, sys.executable, "-m", "drrreg", *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    status, peak_mb = proc.stdout.split()
    return int(status), proc.stderr, float(peak_mb)


# --- segment --------------------------------------------------------------------------------------------------------
@pytest.fixture
def ellipse(tmp_path):
    v, u = np.mgrid[0:120, 0:160]
    image = np.where((u - 80) ** 2 / 30 ** 2 + (v - 60) ** 2 / 20 ** 2 < 1, 60, 200).astype(np.uint8)
    path = tmp_path / "img.png"
    cv2.imwrite(str(path), image)
    return path


SEGMENT = ["--roi-box", "30", "20", "130", "100", "--method", "otsu"]


def test_segment_mask_into_a_folder_that_is_a_file_fails_before_any_work(ellipse, tmp_path, capsys):
    (tmp_path / "taken").write_text("a file, not a folder")
    out = tmp_path / "outline.csv"
    fails(["segment", ellipse, *SEGMENT, "--out", out, "--mask", tmp_path / "taken" / "mask.png"], capsys,
          tmp_path / "taken" / "mask.png", "not a folder")
    assert not out.exists() and (tmp_path / "taken").read_text() == "a file, not a folder"


@pytest.mark.parametrize("option, name, fragments", [
    ("--mask", "mask.xyz", ["mask.xyz", ".png, .tif, .tiff, .npy"]),
    ("--mask", "mask.jpg", ["mask.jpg", ".png, .tif, .tiff, .npy"]),
    ("--overlay", "overlay.xyz", ["--overlay", "overlay.xyz", ".png"]),
])
def test_segment_refuses_an_unknown_output_type_before_any_work(ellipse, tmp_path, capsys, option, name, fragments):
    out = tmp_path / "outline.csv"
    fails(["segment", ellipse, *SEGMENT, "--out", out, option, tmp_path / name], capsys, *fragments)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["img.png"]


@pytest.mark.parametrize("method", ["chan_vese", "geodesic", "otsu"])
def test_segment_of_a_uniform_roi_is_an_error_and_keeps_the_earlier_outline(ellipse, tmp_path, capsys, method):
    out = tmp_path / "outline.csv"
    assert main(["segment", str(ellipse), *SEGMENT, "--out", str(out)]) == 0
    before = out.read_bytes()
    black = tmp_path / "black.png"
    cv2.imwrite(str(black), np.zeros((120, 160), np.uint8))
    fails(["segment", black, "--roi-box", "30", "20", "130", "100", "--method", method, "--out", out,
           "--mask", tmp_path / "mask.png"], capsys, "uniform", "ROI")
    assert out.read_bytes() == before and not (tmp_path / "mask.png").exists() and not leftovers(tmp_path)


def test_segment_with_an_empty_roi_mask_is_an_error(ellipse, tmp_path, capsys):
    roi = tmp_path / "roi.png"
    cv2.imwrite(str(roi), np.zeros((120, 160), np.uint8))
    fails(["segment", ellipse, "--roi", roi, "--out", tmp_path / "outline.csv"], capsys, "ROI holds no pixel")
    assert not (tmp_path / "outline.csv").exists()


@pytest.mark.parametrize("name", ["new/folder/mask.png", "mask.tif", "mask.npy"])
def test_segment_writes_its_mask_atomically_in_each_type(ellipse, tmp_path, name):
    out, mask_path = tmp_path / "outline.csv", tmp_path / name
    assert main(["segment", str(ellipse), *SEGMENT, "--out", str(out), "--mask", str(mask_path)]) == 0
    v, u = np.mgrid[0:120, 0:160]
    inside = (u - 80) ** 2 / 30 ** 2 + (v - 60) ** 2 / 20 ** 2 < 1
    mask = read_mask(mask_path)
    assert mask.shape == inside.shape and np.mean(mask != inside) < 0.01
    assert len(read_outline_csv(out)) > 50 and not leftovers(tmp_path)


# --- image and volume sizes, from the header --------------------------------------------------------------------------
def zeros_png(path: Path, width: int, height: int) -> Path:
    """A valid black RGB PNG of any size, written in a fraction of a second (about 500 KB for 13000 x 13000).

    The deflate stream repeats one fully flushed block of a MiB of zeros (each
    such block stands alone); the checksum is that of the whole raw data.
    """
    raw = height * (1 + 3 * width)  # a filter byte per row, then RGB
    block = bytes(1 << 20)
    deflate = zlib.compressobj(9, zlib.DEFLATED, -15)
    first = deflate.compress(block) + deflate.flush(zlib.Z_FULL_FLUSH)
    repeated = deflate.compress(block) + deflate.flush(zlib.Z_FULL_FLUSH)
    assert first == repeated
    count, rest = divmod(raw, len(block))
    tail = zlib.compressobj(9, zlib.DEFLATED, -15)
    adler = 1
    for _ in range(count):
        adler = zlib.adler32(block, adler)
    stream = b"\x78\xda" + first * count + tail.compress(bytes(rest)) + tail.flush() + struct.pack(
        ">I", zlib.adler32(bytes(rest), adler))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", stream) + chunk(b"IEND", b""))
    return path


def test_zeros_png_is_a_valid_image(tmp_path):
    image = read_image(zeros_png(tmp_path / "small.png", 3000, 7))
    assert image.shape == (7, 3000) and not image.any()


@pytest.mark.slow  # a fresh process
def test_a_small_png_of_a_huge_image_is_refused_from_its_header(tmp_path):
    big = zeros_png(tmp_path / "big.png", 13000, 13000)
    assert big.stat().st_size < 600_000
    status, err, peak_mb = run_cli("segment", big, "--roi-box", "0", "0", "100", "100", "--out", tmp_path / "o.csv")
    assert status == 2 and err.startswith("drrreg: error: "), err
    for fragment in (big, "13000x13000 px", str(MAX_IMAGE_PIXELS), "downsample"):
        assert str(fragment) in err, err
    assert "unknown error" not in err and "DecompressionBomb" not in err
    assert peak_mb < 450, f"{peak_mb:.0f} MB: the pixels were decoded (13000^2 RGB is 507 MB)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["big.png"]


def test_an_image_beyond_pillows_own_limit_is_refused_in_drrregs_words(tmp_path):
    big = zeros_png(tmp_path / "big.png", 20000, 20000)  # 400 M pixels: Pillow's bomb guard fires on opening
    for name in ("big.png", "big_as.tif.png"):  # and a file named .png whose header is not a PNG's
        path = tmp_path / name
        if name != "big.png":
            tifffile.imwrite(path, shape=(20000, 20000), dtype=np.uint8)
        with pytest.raises(InputError) as info:
            read_image(path)
        message = str(info.value)
        assert message.startswith(f"{path}: ") and ("20000x20000 px" in message or "400000000 pixels" in message)
        assert str(MAX_IMAGE_PIXELS) in message and "unknown error" not in message, message
    assert big.stat().st_size < 2_000_000


@pytest.mark.slow  # a fresh process
def test_a_huge_tiff_is_refused_from_its_header(tmp_path):
    big = tmp_path / "big.tif"
    tifffile.imwrite(big, shape=(20000, 20000), dtype=np.uint8)  # sparse: a few KB on disk
    status, err, peak_mb = run_cli("segment", big, "--roi-box", "0", "0", "100", "100", "--out", tmp_path / "o.csv")
    assert status == 2 and str(big) in err and "20000x20000 px" in err, err
    assert peak_mb < 350, f"{peak_mb:.0f} MB: the pixels were decoded (20000^2 is 400 MB)"


def test_volume_stacks_have_a_slice_and_a_voxel_limit(tmp_path):
    wide = tmp_path / "wide.tif"
    tifffile.imwrite(wide, shape=(2, 20000, 20000), dtype=np.uint8, photometric="minisblack")
    with pytest.raises(InputError, match=r"wide.tif.*slice 0.*20000x20000 px"):
        read_volume(wide, voxel_size_mm=(1, 1, 1))
    deep = tmp_path / "deep.tif"
    tifffile.imwrite(deep, shape=(1025, 1024, 1024), dtype=np.uint8, photometric="minisblack")
    with pytest.raises(InputError, match=rf"deep.tif.*1025 x 1024 x 1024 voxels.*at most {MAX_VOLUME_VOXELS}"):
        read_volume(deep, voxel_size_mm=(1, 1, 1))
    assert 512 ** 3 <= MAX_VOLUME_VOXELS  # a 512^3 CT passes


# --- masks in an alpha channel ---------------------------------------------------------------------------------------
def test_a_mask_in_the_alpha_channel_is_read_from_it_with_a_warning(tmp_path, caplog):
    inside = np.zeros((40, 50), bool)
    inside[10:30, 15:35] = True
    rgba = np.zeros((40, 50, 4), np.uint8)
    rgba[..., :3] = 255  # white everywhere: the picture is the transparency
    rgba[..., 3] = inside * 255
    path = tmp_path / "mask.png"
    cv2.imwrite(str(path), rgba)
    with caplog.at_level(logging.WARNING, logger="drrreg"):
        mask = read_mask(path)
    np.testing.assert_array_equal(mask, inside)
    assert "alpha" in caplog.text and str(path) in caplog.text

    rgba[..., :3] = np.where(inside, 60, 200)[..., None].astype(np.uint8)  # colours and alpha both vary
    rgba[..., 3] = 128 + 127 * inside[::-1]
    cv2.imwrite(str(path), rgba)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="drrreg"):
        image = read_image(path)
    np.testing.assert_allclose(image, np.where(inside, 60, 200), atol=0.5)  # luminance of grey: the grey
    assert "ignored" in caplog.text


# --- corrupt STL files -----------------------------------------------------------------------------------------------
def stl_variants(folder: Path) -> dict:
    good = trimesh.creation.icosphere(1, radius=30.0).export(file_type="stl")
    text = trimesh.creation.icosphere(1, radius=30.0).export(file_type="stl_ascii").encode()
    files = {"random": np.random.default_rng(0).bytes(5000), "truncated": good[:len(good) // 2], "empty": b"",
             "cut_ascii": text[:len(text) // 2], "short": good[:40],
             "latin1_name": text.replace(b"solid", b"solid " + LATIN1, 1)}
    for name, data in files.items():
        (folder / f"{name}.stl").write_bytes(data)
    return {name: folder / f"{name}.stl" for name in files}


def test_corrupt_stl_files_are_named_as_not_valid_stl(tmp_path, capsys):
    for name, path in stl_variants(tmp_path).items():
        with pytest.raises(InputError, match="not a valid STL file") as info:
            load_mesh(path)
        assert str(path) in str(info.value) and "charset" not in str(info.value), name
    scene = write_json(tmp_path / "scene.json", scene_dict("random.stl", biplane(1000, 700, 2.0, (64, 64)), np.eye(4)))
    fails(["render", scene, "--out", tmp_path / "r"], capsys, scene, "random.stl", "not a valid STL file",
          absent=["charset_normalizer"])
    assert not (tmp_path / "r").exists()


def test_intact_stl_files_still_load(tmp_path):
    sphere = trimesh.creation.icosphere(1, radius=30.0)
    for kind in ("stl", "stl_ascii"):
        path = tmp_path / f"{kind}.stl"
        sphere.export(path, file_type=kind)
        assert len(load_mesh(path).faces) == len(sphere.faces)
    named = tmp_path / "named.stl"  # a UTF-8 name in an ASCII STL
    named.write_bytes(sphere.export(file_type="stl_ascii").replace("solid", "solid Gelenkfläche", 1).encode())
    assert len(load_mesh(named).faces) == len(sphere.faces)


# --- search ranges, objective weights ---------------------------------------------------------------------------------
@pytest.fixture
def ball_scene(tmp_path):
    trimesh.creation.icosphere(2, radius=30.0).export(tmp_path / "ball.stl")
    (tmp_path / "a_mask.png").write_bytes(b"")
    return scene_dict("ball.stl", biplane(1000, 700, 2.0, (64, 64)), world_from_mesh([5, -10, 20], [1, 2, 3]),
                      {"A": {"mask": "a_mask.png"}}, search={"rotation_deg": 10, "translation_mm": 10})


@pytest.mark.parametrize("key, value, fragments", [
    ("rotation_deg", [20, -20], ["search.rotation_deg", "half-width in deg", "[20, -20]"]),
    ("rotation_deg", {"min": -20, "max": 20}, ["search.rotation_deg", "not a min / max object"]),
    ("translation_mm", "20", ["search.translation_mm", "half-width in mm", "not a string"]),
    ("translation_mm", [5, 5], ["search.translation_mm", "or three (one per axis)"]),
    ("rotation_deg", 0, ["search.rotation_deg", "one positive number"]),
    ("rotation_deg", 400, ["search.rotation_deg", "of at most 180"]),
])
def test_search_ranges_are_named_as_written(ball_scene, tmp_path, capsys, key, value, fragments):
    ball_scene["search"][key] = value
    scene = write_json(tmp_path / "scene.json", ball_scene)
    out = tmp_path / "result.json"
    fails(["register", scene, "--out", out, "--quiet"], capsys, scene, *fragments,
          absent=["rotation_range_deg", "translation_range_mm", "broadcast", "float()"])
    assert not out.exists()


@pytest.mark.parametrize("section, key, value, fragments", [
    ("search", "translation_mm", 1e308, ["search.translation_mm", "of at most 1000"]),
    ("search", "rotation_deg", 1e-308, ["search.rotation_deg", "at least 1e-06"]),
    ("optimizer", "xtol_deg", 1e308, ["xtol_deg must be a number from 1e-12 to 10"]),
    ("optimizer", "xtol_mm", 1e-308, ["xtol_mm must be a number from 1e-12 to 10"]),
    ("optimizer", "ftol_rel", -1, ["ftol_rel must be a number from 1e-15 to 0.5 or null"]),
    ("optimizer", "ftol_abs", 1e-308, ["ftol_abs must be a number from 1e-12"]),
    ("optimizer", "sid_range_mm", 1e308, ["sid_range_mm must be positive and at most 1000"]),
    ("optimizer", "population", 10 ** 9, ["population must be a whole number from 1 to 100000"]),
    ("objective", "iou", 1e308, ["objective: weight of 'iou' must be 0 or from 1e-06 to 1e+06", "scale them"]),
    ("objective", "distance", 1e-308, ["weight of 'distance' must be 0 or from 1e-06"]),
])
def test_settings_of_absurd_magnitude_are_refused_naming_the_key(ball_scene, tmp_path, capsys, section, key, value,
                                                                  fragments):
    ball_scene.setdefault(section, {})[key] = value
    if key == "sid_range_mm":
        ball_scene["optimizer"]["estimate_sid"] = True
    scene = write_json(tmp_path / "scene.json", ball_scene)
    fails(["register", scene, "--out", tmp_path / "r.json", "--quiet"], capsys, scene, *fragments,
          absent=["nlopt", "SVD", "bad_alloc"])
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("key, value, fragment", [
    ("max_evals", -1, "optimizer.max_evals: the global search's evaluation budget"),
    ("max_evals", 10 ** 30, "optimizer.max_evals"),
    ("time_limit_s", "60", "optimizer.time_limit_s: must be a positive number of seconds"),
    ("global", 3, "optimizer.global: must be an nlopt algorithm name"),
])
def test_optimizer_keys_are_named_as_written(ball_scene, tmp_path, capsys, key, value, fragment):
    ball_scene["optimizer"] = {key: value}
    scene = write_json(tmp_path / "scene.json", ball_scene)
    fails(["register", scene, "--out", tmp_path / "r.json", "--quiet"], capsys, scene, fragment,
          absent=["global_max_evals", "max_seconds", "global_algorithm"])


def test_an_objective_of_zero_weights_is_refused(ball_scene, tmp_path, capsys):
    ball_scene["objective"] = {"distance": 0, "iou": 0.0}
    scene = write_json(tmp_path / "scene.json", ball_scene)
    fails(["register", scene, "--out", tmp_path / "r.json", "--quiet"], capsys, scene, "objective",
          "every weight is 0")


@pytest.fixture
def ball_sequence(tmp_path):
    trimesh.creation.icosphere(2, radius=30.0).export(tmp_path / "ball.stl")
    views = biplane(1000, 700, 2.0, (64, 64))
    for name in views:
        (tmp_path / name).mkdir()
        (tmp_path / name / "m_0.png").write_bytes(b"")
    return {"bones": [{"name": "ball", "mesh": "ball.stl",
                       "initial_pose": {"world_from_mesh": np.eye(4).tolist()}}],
            "views": [{"name": n, "fluoroscope": f.to_dict(), "frames": f"{n}/m_*.png"} for n, f in views.items()]}


@pytest.mark.parametrize("section, key, value, fragments", [
    ("tracking", "rotation_deg", [5, -5], ["tracking.rotation_deg", "half-width in deg", "one positive number"]),
    ("tracking", "translation_mm", {"min": -5, "max": 5}, ["tracking.translation_mm", "min / max"]),
    ("tracking", "max_evals", 10 ** 400, ["tracking.max_evals", "whole number"]),
    ("tracking", "xtol_deg", 1e308, ["tracking: xtol_deg must be a number from 1e-12 to 10"]),
    ("search", "rotation_deg", [20, -20], ["search.rotation_deg", "half-width"]),
])
def test_sequence_ranges_are_named_as_written(ball_sequence, tmp_path, capsys, section, key, value, fragments):
    ball_sequence[section] = {key: value}
    sequence = write_json(tmp_path / "sequence.json", ball_sequence)
    out = tmp_path / "poses.csv"
    fails(["track", sequence, "--out", out, "--quiet"], capsys, sequence, *fragments,
          absent=["rotation_range_deg", "translation_range_mm"])
    assert not out.exists()


# --- files that are not UTF-8 ----------------------------------------------------------------------------------------


def test_non_utf8_text_files_are_named(ball_scene, ball_sequence, tmp_path, capsys):
    scene = tmp_path / "scene.json"
    scene.write_bytes(json.dumps({**ball_scene, "notes": ["@"]}).encode().replace(b"@", LATIN1))
    fails(["register", scene, "--out", tmp_path / "r.json"], capsys, scene, "scene file is not UTF-8 text",
          "byte 0xe4", "save it as UTF-8")
    sequence = tmp_path / "sequence.json"
    sequence.write_bytes(json.dumps({**ball_sequence, "polarity": "@"}).encode().replace(b"@", LATIN1))
    fails(["track", sequence, "--out", tmp_path / "p.csv"], capsys, sequence, "sequence file is not UTF-8 text")
    manifest = tmp_path / "manifest.json"
    manifest.write_bytes(b'["' + LATIN1 + b'.json"]')
    fails(["batch", manifest, "--out", tmp_path / "batch"], capsys, manifest, "manifest is not UTF-8 text")
    points = tmp_path / "points.csv"
    points.write_bytes(b"X,Y,Z,u,v\n1,2,3,4,5 # " + LATIN1 + b"\n")
    fails(["calibrate", "dlt", points, "--image-size", "64", "64", "--out", tmp_path / "f.json"], capsys, points,
          "calibration points CSV is not UTF-8 text")
    poses = tmp_path / "poses.csv"
    poses.write_bytes(b"frame,bone," + LATIN1 + b"\n")
    fails(["export-tra", poses, "--out", tmp_path / "p.tra"], capsys, poses, "track CSV is not UTF-8 text")
    trial = tmp_path / "trial.cfg"
    trial.write_bytes(b"# " + LATIN1 + b"\nmayaCam_csv cam01.txt\n")
    fails(["import-autoscoper", trial, "--out", tmp_path / "s.json"], capsys, trial,
          "Autoscoper trial file is not UTF-8 text")
    outline = tmp_path / "outline.csv"
    outline.write_bytes(b"x,y\n1,2\n3,4\n5,6 " + LATIN1 + b"\n")
    with pytest.raises(InputError, match="outline.csv: the outline CSV is not UTF-8 text"):
        read_outline_csv(outline)
    runs = tmp_path / "runs.csv"
    runs.write_bytes(b"case,seed," + LATIN1 + b"\n")
    with pytest.raises(InputError, match="runs.csv: the study's runs.csv is not UTF-8 text"):
        study.read_runs(runs)
    assert not any((tmp_path / name).exists() for name in ("r.json", "p.csv", "batch", "f.json", "p.tra", "s.json"))


# --- sizes and GL -----------------------------------------------------------------------------------------------------
def test_a_target_of_the_wrong_size_says_what_to_fix_in_the_file(ball_scene, tmp_path):
    cv2.imwrite(str(tmp_path / "a_mask.png"), np.zeros((48, 64), np.uint8))
    scene = load_scene(write_json(tmp_path / "scene.json", ball_scene))
    from drrreg.io.images import read_view_targets

    with pytest.raises(InputError) as info:
        read_view_targets(scene.views["A"])
    message = str(info.value)
    assert "a_mask.png is 64x48 px" in message and "image_size_px is [64, 64]" in message
    assert "downsampled(" not in message and "target." not in message  # no Python call to make


@pytest.mark.slow  # a fresh process
def test_an_egl_driver_failure_says_which_platform_failed_and_what_to_try(tmp_path):
    pytest.importorskip("OpenGL.EGL")
    code = (
        "import sys\n"
        "from OpenGL.EGL import EGLError\n"
        "import pyrender.platforms.egl as egl\n"
        "def fail(self):\n"
        "    raise EGLError(0x3001, None, 'eglInitialize')\n"
        "egl.EGLPlatform.init_context = fail\n"
        "from drrreg.cli import main\n"
        f"sys.exit(main(['demo', '--size', '64', '--out', {str(tmp_path / 'demo')!r}, '--platform', 'egl', "
        "'--quiet']))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300,
                          env={**os.environ, "PYOPENGL_PLATFORM": "egl"})
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("drrreg: error: the EGL platform failed") and "Traceback" not in proc.stderr
    assert "EGL_NOT_INITIALIZED" in proc.stderr and "PYOPENGL_PLATFORM=osmesa" in proc.stderr
    assert "scripts/setup.sh" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "demo").exists()


def test_render_writes_nothing_when_a_later_view_fails(ball_scene, tmp_path, capsys, monkeypatch):
    from drrreg.errors import GeometryError
    from drrreg.render import Renderer

    scene = write_json(tmp_path / "scene.json", ball_scene)  # views A and B
    render, calls = Renderer.render, []

    def second_view_fails(self, fluoroscope, *args, **kwargs):
        calls.append(fluoroscope)
        if len(calls) > 1:  # view A rendered; view B's driver call fails
            raise GeometryError("view B: the driver lost the context")
        return render(self, fluoroscope, *args, **kwargs)

    monkeypatch.setattr(Renderer, "render", second_view_fails)
    out = tmp_path / "renders"
    fails(["render", scene, "--kind", "silhouette", "--out", out], capsys, "view B")
    assert len(calls) == 2 and not out.exists()  # view A's image was made, and not written


# --- calibration -----------------------------------------------------------------------------------------------------
def test_a_poor_dlt_fit_is_written_with_a_warning_giving_the_figures(tmp_path, capsys):
    pose = world_from_source_looking_at([30.0, -750.0, 40.0], [0.0, 0.0, 0.0], up=(0.1, 0.0, 1.0))
    truth = PerspectiveFluoroscope(1100.0, 0.35, (1024, 1024), (521.3, 497.8), pose)
    cage = calibration_cage(40, 150.0, "two-plane")
    uv = truth.project(cage) + np.random.default_rng(1).normal(0, 8.0, (len(cage), 2))  # markers mislocated
    points = tmp_path / "points.csv"
    points.write_text("X,Y,Z,u,v\n" + "".join(f"{x},{y},{z},{u},{v}\n" for (x, y, z), (u, v) in zip(cage, uv)))
    out = tmp_path / "fluoroscope.json"
    capsys.readouterr()
    assert main(["calibrate", "dlt", str(points), "--image-size", "1024", "1024", "--pixel-spacing", "0.35",
                 "--out", str(out)]) == 0
    err = capsys.readouterr().err
    rms = json.loads(out.read_text())["calibration"]["rms_reprojection_px"]
    assert rms > 5 and f"drrreg: warning: {points}: suspect fit: reprojection RMS {rms:.3g} px" in err, err
    assert "principal point" not in err  # it lies inside the image

    # A camera aimed beside the cage, its image cropped to the markers: the principal point lies outside.
    beside = PerspectiveFluoroscope(1100.0, 0.35, (1024, 1024), (521.3, 497.8),
                                    world_from_source_looking_at([30.0, -750.0, 40.0], [150.0, 0.0, 0.0]))
    exact = beside.project(cage)
    cropped = exact - exact.min(axis=0) + 1.0
    size = (int(cropped[:, 0].max()) + 2, int(cropped[:, 1].max()) + 2)
    points.write_text("X,Y,Z,u,v\n" + "".join(f"{x},{y},{z},{u},{v}\n" for (x, y, z), (u, v) in zip(cage, cropped)))
    assert main(["calibrate", "dlt", str(points), "--image-size", str(size[0]), str(size[1]), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    principal = json.loads(out.read_text())["calibration"]["principal_point_px"]
    assert not (0 <= principal[0] < size[0] and 0 <= principal[1] < size[1])
    assert (f"suspect fit: the principal point ({principal[0]:.1f}, {principal[1]:.1f}) px lies outside the "
            f"{size[0]}x{size[1]} px image") in err, err
    assert "reprojection RMS" not in err


def test_register_into_a_folder_that_is_a_file_is_refused_before_registering(ball_scene, tmp_path, capsys,
                                                                             gl_platform):
    scene = write_json(tmp_path / "scene.json", ball_scene)  # its empty mask file would fail the registration
    (tmp_path / "results").write_text("a file")
    fails(["register", scene, "--out", tmp_path / "results" / "r.json", "--quiet", "--platform", gl_platform], capsys,
          tmp_path / "results" / "r.json", "not a folder", absent=["a_mask.png"])
    assert (tmp_path / "results").read_text() == "a file" and not leftovers(tmp_path)


@pytest.mark.parametrize("option, value", [("--max-evals", "0"), ("--seed", "-1"), ("--seed", "x"),
                                           ("--max-evals", str(2 ** 40))])
def test_register_overrides_are_checked_under_their_option_names(ball_scene, tmp_path, capsys, option, value):
    scene = write_json(tmp_path / "scene.json", ball_scene)
    with pytest.raises(SystemExit) as exit_info:
        main(["register", str(scene), "--out", str(tmp_path / "r.json"), option, value])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and f"argument {option}: must be a whole number" in err, err
    assert "global_max_evals" not in err and not (tmp_path / "r.json").exists()


# --- outputs that are inputs, read-only, dangling links, FIFOs: refused before any work ---------------------------
@pytest.fixture
def inputs(tmp_path, ball_scene, ball_sequence):
    """One input file of each kind a command reads (the checks come first: most need not be valid)."""
    files = {"scene": write_json(tmp_path / "scene.json", ball_scene),
             "sequence": write_json(tmp_path / "sequence.json", ball_sequence),
             "manifest": write_json(tmp_path / "manifest.json", ["scene.json"])}
    result = {"scene": str(files["scene"]), "world_from_mesh": np.eye(4)}
    files |= {"result": write_json(tmp_path / "result.json", result), "mesh": tmp_path / "ball.stl",
              "mask": tmp_path / "a_mask.png"}
    for name, text in (("camera", "cam.txt"), ("trial", "trial.cfg"), ("poses", "poses.csv")):
        files[name] = tmp_path / text
        files[name].write_text(f"{name}\n")
    files["image"] = tmp_path / "frame.png"
    cv2.imwrite(str(files["image"]), np.full((16, 16), 90, np.uint8))
    return files


#: Per subcommand: the input an output is made equal to, and the command line writing `out`.
SAME_FILE = {
    "render": ("scene", lambda p, out: ["render", p["scene"], "--out", out]),
    "register": ("scene", lambda p, out: ["register", p["scene"], "--out", out, "--quiet"]),
    "score": ("scene", lambda p, out: ["score", p["scene"], "--out", out]),
    "calibrate": ("camera", lambda p, out: ["calibrate", "mayacam", p["camera"], "--out", out]),
    "import-autoscoper": ("trial", lambda p, out: ["import-autoscoper", p["trial"], "--out", out]),
    "export-tra": ("poses", lambda p, out: ["export-tra", p["poses"], "--out", out]),
    "init": ("scene", lambda p, out: ["init", p["scene"], "--landmarks-2d", p["poses"], "--landmarks-3d", p["poses"],
                                      "--out", out]),
    "segment": ("image", lambda p, out: ["segment", p["image"], "--roi-box", "0", "0", "9", "9", "--out", out]),
    "study": ("mesh", lambda p, out: ["study", "thesis", "--mesh", p["mesh"], "--out", out, "--quiet"]),
    "track": ("sequence", lambda p, out: ["track", p["sequence"], "--out", out, "--quiet"]),
    "batch": ("manifest", lambda p, out: ["batch", p["manifest"], "--out", out, "--quiet"]),
    "evaluate": ("result", lambda p, out: ["evaluate", p["result"], p["scene"], "--out", out]),
    "mesh": ("mesh", lambda p, out: ["mesh", p["mesh"], "--subdivide", "1", "--out", out]),
}
#: Subcommands that read no file of the user's.
NO_INPUT = {"rig", "demo"}


def subcommands() -> dict:
    from drrreg.cli import build_parser

    (action,) = [a for a in build_parser()._actions if a.choices and a.dest == "command"]
    return action.choices


def test_every_subcommand_is_in_the_same_file_scan():
    commands = subcommands()
    assert set(commands) == set(SAME_FILE) | NO_INPUT, "add the new subcommand to SAME_FILE (or NO_INPUT)"
    for name in NO_INPUT:  # no positional argument: no input file
        assert not [a for a in commands[name]._actions if not a.option_strings], name


@pytest.mark.parametrize("link", ["same", "symlink", "hardlink"])
@pytest.mark.parametrize("command", sorted(SAME_FILE))
def test_no_subcommand_writes_an_output_onto_its_input(inputs, tmp_path, capsys, command, link):
    key, argv = SAME_FILE[command]
    source = inputs[key]
    out = source if link == "same" else tmp_path / f"alias_{source.name}"
    if link == "symlink":
        out.symlink_to(source)
    elif link == "hardlink":
        os.link(source, out)
    before = source.read_bytes()
    listing = sorted(p.name for p in tmp_path.rglob("*"))
    fails(argv(inputs, out), capsys, f"{out}: is the input", source.name)
    assert source.read_bytes() == before and sorted(p.name for p in tmp_path.rglob("*")) == listing
    assert out.is_symlink() == (link == "symlink")


@pytest.mark.parametrize("argv, key", [
    (lambda p: ["register", p["scene"], "--out", p["mask"], "--quiet"], "mask"),  # a target image of the scene
    (lambda p: ["register", p["scene"], "--out", p["scene"].parent / "r.json", "--overlay", p["mask"]], "mask"),
    (lambda p: ["track", p["sequence"], "--out", p["sequence"].parent / "A" / "m_0.png"], None),  # a frame file
    (lambda p: ["track", p["sequence"], "--out", p["mesh"]], "mesh"),
    (lambda p: ["evaluate", p["result"], p["scene"], "--out", p["scene"].parent / "e.csv", "--figure", p["scene"]],
     "scene"),
    (lambda p: ["evaluate", p["result"], "--out", p["scene"].parent / "e.csv", "--figure", p["result"]], "result"),
    (lambda p: ["evaluate", p["result"], "--out", p["scene"]], "scene"),  # the truth is the scene's the result names
    (lambda p: ["batch", p["manifest"], "--out", p["scene"].parent, "--quiet"], "scene"),  # OUT/scene.json: its result
    (lambda p: ["segment", p["image"], *SEGMENT, "--out", p["image"].parent / "o.csv", "--mask", p["image"]],
     "image"),
    (lambda p: ["segment", p["image"], *SEGMENT, "--out", p["image"].parent / "o.csv", "--overlay", p["image"]],
     "image"),
    (lambda p: ["import-autoscoper", p["trial"], "--initial-tra", f"bone={p['poses']}", "--out", p["poses"]],
     "poses"),
])
def test_outputs_onto_the_files_a_command_reads_are_refused(inputs, tmp_path, capsys, argv, key):
    args = argv(inputs)
    victim = inputs[key] if key else tmp_path / "A" / "m_0.png"
    before = victim.read_bytes()
    fails(args, capsys, f"{victim}: is the input", "choose another output path")
    assert victim.read_bytes() == before and not leftovers(tmp_path)
    assert not (tmp_path / "r.json").exists() and not (tmp_path / "o.csv").exists()


def test_an_input_inside_an_output_folder_is_refused_where_it_would_be_overwritten(ball_scene, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    for name in ("A_silhouette.png", "A_overlay.png"):  # view A's mask, named as a render or an overlay of view A
        (out / name).write_bytes(b"the user's mask")
    views = [{**ball_scene["views"][0], "mask": "out/A_silhouette.png"}, ball_scene["views"][1]]
    scene = write_json(tmp_path / "scene.json", {**ball_scene, "views": views})
    fails(["render", scene, "--out", out], capsys, f"--out {out / 'A_silhouette.png'}: is the input")
    views[0]["mask"] = "out/A_overlay.png"
    scene = write_json(tmp_path / "scene.json", {**ball_scene, "views": views})
    fails(["register", scene, "--out", tmp_path / "r.json", "--overlay", out, "--quiet"], capsys,
          f"--overlay {out / 'A_overlay.png'}: is the input")
    assert all((out / name).read_bytes() == b"the user's mask" for name in ("A_silhouette.png", "A_overlay.png"))
    assert sorted(p.name for p in out.iterdir()) == ["A_overlay.png", "A_silhouette.png"]
    assert not (tmp_path / "r.json").exists()


RIG = ["rig", "--sid", "1000", "--sod", "700", "--pixel-spacing", "0.5", "--image-size", "64", "64"]


@pytest.mark.parametrize("argv", [
    lambda p, out: [*RIG, "--out", out],
    lambda p, out: ["export-tra", p["poses"], "--out", out],
    lambda p, out: ["import-autoscoper", p["trial"], "--out", out],
    lambda p, out: ["calibrate", "mayacam", p["camera"], "--out", out],
    lambda p, out: ["evaluate", p["result"], "--out", p["scene"].parent / "e.csv", "--figure", out],
], ids=["rig", "export-tra", "import-autoscoper", "calibrate", "evaluate"])
def test_a_read_only_output_is_kept(inputs, tmp_path, capsys, argv):
    out = tmp_path / "kept.out"
    out.write_text("the user's\n")
    out.chmod(0o444)
    fails(argv(inputs, out), capsys, f"{out}: the file exists and is read-only")
    assert out.read_text() == "the user's\n" and out.stat().st_mode & 0o777 == 0o444 and not leftovers(tmp_path)


@pytest.mark.parametrize("argv, option", [
    (lambda p, out: [*RIG, "--out", out], "--out"),
    (lambda p, out: ["render", p["scene"], "--out", out], "--out"),
    (lambda p, out: ["register", p["scene"], "--out", p["scene"].parent / "r.json", "--overlay", out], "--overlay"),
], ids=["rig", "render", "register --overlay"])
def test_a_dangling_output_link_is_refused_and_nothing_is_created_where_it_points(inputs, tmp_path, capsys, argv,
                                                                                  option):
    out = tmp_path / "link"
    out.symlink_to(tmp_path / "elsewhere" / "deeper" / "target")
    fails(argv(inputs, out), capsys, out, "a symbolic link to", "which does not exist")
    assert not (tmp_path / "elsewhere").exists() and not (tmp_path / "r.json").exists() and out.is_symlink()


@pytest.mark.parametrize("argv", [
    lambda p, out: ["register", p["scene"], "--out", p["scene"].parent / "r.json", "--overlay", out, "--quiet"],
    lambda p, out: ["track", p["sequence"], "--out", p["scene"].parent / "r.csv", "--overlay", out, "--quiet"],
    lambda p, out: ["export-tra", p["poses"], "--out", out],
], ids=["register --overlay", "track --overlay", "export-tra"])
def test_a_fifo_output_is_refused_before_any_work(inputs, tmp_path, capsys, argv):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    # the scene's empty mask would fail the registration: the FIFO is named first
    fails(argv(inputs, fifo), capsys, fifo, "FIFO", absent=["a_mask.png"])
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert not (tmp_path / "r.json").exists() and not (tmp_path / "r.csv").exists()


# --- names that become file names --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["../../evil", "a/b", "a\\b", ".hidden", "x\0y", ".."])
def test_a_view_name_that_would_leave_the_output_folder_is_refused(ball_scene, tmp_path, capsys, name):
    ball_scene["views"][0]["name"] = name
    work = tmp_path / "one" / "two"
    work.mkdir(parents=True)
    (work / "a_mask.png").write_bytes(b"")
    trimesh.creation.icosphere(2, radius=30.0).export(work / "ball.stl")
    scene = write_json(work / "scene.json", ball_scene)
    listing = sorted(tmp_path.rglob("*"))
    key = f"{scene}: views[{json.dumps(name)}]: the name becomes part of output file names"
    fails(["render", scene, "--out", work / "renders"], capsys, key, "path separators")
    fails(["register", scene, "--out", work / "r.json", "--overlay", work / "overlays", "--quiet"], capsys, key)
    assert sorted(tmp_path.rglob("*")) == listing


def test_a_bone_name_that_becomes_a_file_name_is_refused(ball_scene, tmp_path, capsys):
    bone = {"name": "../b", "mesh": ball_scene.pop("mesh"), "initial_pose": ball_scene.pop("initial_pose")}
    scene = write_json(tmp_path / "scene.json", {**ball_scene, "bones": [bone]})
    fails(["render", scene, "--out", tmp_path / "renders"], capsys, f'{scene}: bones["../b"]: the name becomes')
    assert not (tmp_path / "renders").exists()


def test_a_sequence_view_name_is_refused_where_overlays_are_named_after_it(ball_sequence, tmp_path, capsys):
    ball_sequence["views"][0]["name"] = "../evil"
    sequence = write_json(tmp_path / "sequence.json", ball_sequence)
    fails(["track", sequence, "--out", tmp_path / "p.csv", "--overlay", tmp_path / "review", "--quiet"], capsys,
          f'{sequence}: views["../evil"]: the name becomes part of output file names')
    assert not (tmp_path / "p.csv").exists() and not (tmp_path / "review").exists()


def test_rig_refuses_view_names_that_would_leave_a_folder(tmp_path, capsys):
    fails([*RIG, "--names", "A", "../x", "--out", tmp_path / "rig.json"], capsys,
          "--names ../x: the name becomes part of output file names")
    assert not (tmp_path / "rig.json").exists()


# --- poses printed with 6 decimals -----------------------------------------------------------------------------------
def six_decimals(T) -> list:
    return np.round(np.asarray(T, dtype=float), 6).tolist()


def test_poses_written_with_six_decimals_are_read_as_rigid_and_clearly_non_rigid_ones_refused(
        ball_scene, tmp_path, capsys, caplog):
    truth = world_from_mesh([111.0, -39.0, 63.0], [12.345678, -3.5, 40.0])  # rounds to 1.3e-6 off orthonormal
    found = world_from_mesh([111.2, -39.0, 63.0], [12.345678, -3.5, 40.0])
    rounded = np.array(six_decimals(truth))[:3, :3]
    assert np.abs(rounded.T @ rounded - np.eye(3)).max() > 1e-6  # what the old 1e-6 tolerance refused
    for view in ball_scene["views"]:
        view["fluoroscope"]["world_from_source"] = six_decimals(view["fluoroscope"]["world_from_source"])
    scene = write_json(tmp_path / "scene.json", {**ball_scene, "initial_pose": {"world_from_mesh": six_decimals(truth)},
                                                 "truth": {"world_from_mesh": six_decimals(truth)}})
    result = write_json(tmp_path / "result.json", {"scene": str(scene), "world_from_mesh": six_decimals(found)})
    out = tmp_path / "errors.csv"
    with caplog.at_level(logging.INFO, logger="drrreg.pose"):
        assert main(["evaluate", str(result), str(scene), "--out", str(out)]) == 0
    assert "truth.world_from_mesh: re-orthonormalised (max |R^T R - I| = 1.27e-06" in caplog.text, caplog.text
    geodesic = float(out.read_text().splitlines()[1].split(",")[7])
    assert geodesic == pytest.approx(geodesic_angle_deg(found, truth), abs=1e-4)
    load_scene(scene)  # the initial pose and the views' world_from_source: accepted

    for name, bad in (("scale", np.diag([1.01, 1.01, 1.01, 1.0]) @ found),
                      ("shear", np.array([[1, 0.01, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]) @ found)):
        write_json(result, {"scene": str(scene), "world_from_mesh": six_decimals(bad)})
        fails(["evaluate", result, scene, "--out", out], capsys, f"{result}: world_from_mesh is not a rotation",
              "not rigid")


# --- NIfTI volumes ---------------------------------------------------------------------------------------------------
def ct_cube_nifti(path: Path, **header) -> Path:
    """A 24^3 NIfTI of 1 mm voxels stored as HU + 1024: a 12 mm cube of 1000 HU in air, scl_inter -1024."""
    nibabel = pytest.importorskip("nibabel")
    stored = np.full((24, 24, 24), 24, np.int16)  # -1000 HU
    stored[6:18, 6:18, 6:18] = 2024  # 1000 HU
    image = nibabel.Nifti1Image(stored, np.eye(4))
    image.header.set_slope_inter(1, -1024)
    nibabel.save(image, path)
    return path


def test_a_nifti_with_an_intercept_is_scaled_once(tmp_path, capsys):
    nibabel = pytest.importorskip("nibabel")
    ct = ct_cube_nifti(tmp_path / "ct.nii.gz")
    values = read_volume_values(ct).values
    assert values.dtype == np.float32
    np.testing.assert_array_equal(values, nibabel.load(ct).get_fdata().transpose(2, 1, 0))
    assert values.min() == -1000 and values.max() == 1000
    out = tmp_path / "cube.stl"
    assert main(["mesh", str(ct), "--threshold", "200", "--out", str(out)]) == 0  # twice scaled: no bone at 200 HU
    assert load_mesh(out).volume == pytest.approx(12 ** 3, rel=0.1)


def test_a_nifti_without_a_voxel_size_is_refused_naming_pixdim(tmp_path, capsys):
    ct = ct_cube_nifti(tmp_path / "ct.nii")
    raw = bytearray(ct.read_bytes())
    raw[80:92] = struct.pack("<3f", 0, 0, 0)  # pixdim[1:4]
    raw[252:256] = struct.pack("<2h", 0, 0)  # qform_code, sform_code: the affine is pixdim's
    ct.write_bytes(bytes(raw))
    fails(["mesh", ct, "--threshold", "200", "--out", tmp_path / "m.stl"], capsys, ct, "pixdim[1:4]",
          "[0.0, 0.0, 0.0]", "no voxel size")
    assert not (tmp_path / "m.stl").exists()


def test_cifti_and_four_d_niftis_are_refused_in_words(tmp_path, capsys):
    nibabel = pytest.importorskip("nibabel")
    from nibabel import cifti2

    brain = cifti2.BrainModelAxis.from_mask(np.ones((2, 2, 2), bool), affine=np.eye(4))
    cifti = tmp_path / "scan.dtseries.nii"
    cifti2.Cifti2Image(np.zeros((3, len(brain)), np.float32), header=(cifti2.SeriesAxis(0, 1, 3), brain)).to_filename(
        cifti)
    fails(["mesh", cifti, "--threshold", "200", "--out", tmp_path / "m.stl"], capsys, cifti, "Cifti2Image",
          "not a NIfTI-1 or NIfTI-2 volume", absent=["AttributeError"])
    series = tmp_path / "series.nii"
    nibabel.save(nibabel.Nifti1Image(np.zeros((4, 4, 4, 3), np.int16), np.eye(4)), series)
    fails(["mesh", series, "--threshold", "200", "--out", tmp_path / "m.stl"], capsys, series, "3 dimensions",
          "(4, 4, 4, 3)")
    assert not (tmp_path / "m.stl").exists()


def test_an_nrrd_of_too_few_dimensions_gives_its_sizes_as_plain_numbers(tmp_path, capsys):
    nrrd = pytest.importorskip("nrrd")
    line = tmp_path / "line.nrrd"
    nrrd.write(str(line), np.zeros(27, np.int16))
    fails(["mesh", line, "--threshold", "200", "--out", tmp_path / "m.stl"], capsys, line, "needs 3 dimensions",
          "has 1 (sizes [27])", absent=["np."])
    assert not (tmp_path / "m.stl").exists()


@pytest.mark.parametrize("check, value, fragment", [
    ("finite", np.float64("nan"), "got nan"),
    ("positive", np.int64(0), "got 0"),
    ("finite_pair", np.array([1.0, np.inf]), "got [1.0, inf]"),
    ("positive_pair", (np.int64(640), np.int64(0)), "got (640, 0)"),
])
def test_checks_of_numpy_values_name_them_as_plain_numbers(check, value, fragment):
    from drrreg import checks

    with pytest.raises(InputError, match=r"^x must .*") as caught:
        getattr(checks, check)(value, "x")
    assert str(caught.value).endswith(fragment) and "np." not in str(caught.value) and "array" not in str(caught.value)


def test_a_volume_that_cannot_fit_in_memory_is_refused_from_its_header(tmp_path, capsys, monkeypatch):
    nibabel = pytest.importorskip("nibabel")
    import drrreg.io.volumes

    ct = ct_cube_nifti(tmp_path / "ct.nii")
    monkeypatch.setattr(drrreg.io.volumes, "_available_memory_bytes", lambda: 100_000)

    def never(*args, **kwargs):
        raise AssertionError("the voxels were read")

    monkeypatch.setattr(nibabel.Nifti1Image, "get_fdata", never)
    fails(["mesh", ct, "--threshold", "200", "--out", tmp_path / "m.stl"], capsys, ct, "24 x 24 x 24 voxels of 2 bytes",
          "needs about 0.0 GiB", "crop it", "downsample")


def test_a_ct_of_a_bone_in_half_a_percent_of_its_voxels_renders_and_scores_from_its_own_surface(tmp_path, renderer,
                                                                                                   gl_platform,
                                                                                                   monkeypatch):
    import drrreg.model

    nrrd = pytest.importorskip("nrrd")
    k, j, i = np.indices((64, 64, 64), dtype=float)
    r = np.sqrt(((i - 32) / 8) ** 2 + ((j - 30) / 7) ** 2 + ((k - 33) / 9) ** 2)
    hu = np.where(r <= 1.0, np.where(r > 0.75, 1500.0, 300.0), -1000.0)  # cortex around marrow, padded with air
    assert np.mean(r <= 1.0) < 0.01
    nrrd.write(str(tmp_path / "ct.nrrd"), hu.transpose(2, 1, 0).astype(np.int16),
               {"space": "left-posterior-superior", "space directions": np.eye(3), "space origin": np.zeros(3)})
    views = biplane(1000, 700, 1.0, (64, 64))
    pose = world_from_mesh([0, 0, 0], [-32.0, -30.0, -33.0], "rotvec")  # the bone's centre at the isocentre
    disk = cv2.circle(np.zeros((64, 64), np.uint8), (32, 32), 12, 255, -1)
    for name in views:
        cv2.imwrite(str(tmp_path / f"{name}_mask.png"), disk)
    scene = write_json(tmp_path / "scene.json", {
        "bones": [{"name": "bone", "volume": "ct.nrrd", "initial_pose": {"world_from_mesh": pose.tolist()}}],
        "views": [{"name": name, "mask": f"{name}_mask.png", "roi": {"margin_mm": 5}, "fluoroscope": view.to_dict()}
                  for name, view in views.items()]})
    with monkeypatch.context() as patched:
        patched.setattr(drrreg.model, "mesh_from_volume", lambda *a: pytest.fail("a mesh was made for a DRR"))
        assert main(["render", str(scene), "--kind", "volume_drr", "--out", str(tmp_path / "drr"),
                     "--platform", gl_platform]) == 0
    assert np.load(tmp_path / "drr" / "A_volume_drr.npy").max() > 0
    model = load_scene(scene).bones[0].model
    assert model.mesh.volume == pytest.approx(4 / 3 * np.pi * 8 * 7 * 9, rel=0.15)  # the bone's outer surface
    assert main(["score", str(scene), "--out", str(tmp_path / "score.json"), "--platform", gl_platform]) == 0
    assert np.isfinite(json.loads((tmp_path / "score.json").read_text())["bones"]["bone"]["objective"])


# --- export-tra of hand-edited or flagged track CSVs -----------------------------------------------------------------
def track_csv(path: Path, frames, flags=None, final_newline: bool = True) -> Path:
    """A track CSV of bone "rad": frame f at a rotation of f deg about z, each frame's flag from `flags` (ok)."""
    from drrreg.track import COLUMNS, POSE_COLUMNS, write_poses

    rows = []
    for frame in frames:
        row = {c: np.nan for c in COLUMNS}
        flag = (flags or {}).get(frame, "ok")
        row.update(frame=frame, bone="rad", evaluations=10, objective=0.1, seconds=1.0, flag=flag)
        if flag != "missing_frame":
            row.update(zip(POSE_COLUMNS, world_from_mesh([0, 0, frame], [1.0, 2.0, 3.0], "xyz").ravel().tolist()))
        rows.append(row)
    write_poses(path, rows)
    if not final_newline:
        path.write_text(path.read_text().removesuffix("\n"))
    return path


def test_export_tra_keeps_the_last_frame_of_a_csv_without_a_final_newline(tmp_path, capsys):
    from drrreg.io.autoscoper import read_tra

    poses = track_csv(tmp_path / "poses.csv", [0, 1, 2], final_newline=False)
    tra = tmp_path / "rad.tra"
    assert main(["export-tra", str(poses), "--out", str(tra)]) == 0
    got = read_tra(tra)
    assert len(got) == 3 and all(p is not None for p in got)
    np.testing.assert_allclose(got[2], world_from_mesh([0, 0, 2], [1.0, 2.0, 3.0], "xyz"), atol=1e-12)
    poses.write_text(poses.read_text()[:-5])  # a line cut by an interruption: left out, with a warning
    capsys.readouterr()
    assert main(["export-tra", str(poses), "--out", str(tra)]) == 0
    warned = capsys.readouterr().err
    assert len(read_tra(tra)) == 2 and f"drrreg: warning: {poses}: its last line is incomplete" in warned


def test_export_tra_refuses_a_duplicated_frame_naming_it(tmp_path, capsys):
    poses = track_csv(tmp_path / "poses.csv", [0, 1, 2, 1])
    tra = tmp_path / "rad.tra"
    fails(["export-tra", poses, "--out", tra], capsys, f"{poses}, line 5: frame 1 of rad is also on line 3",
          "one row per frame")
    assert not tra.exists()


def test_export_tra_refuses_a_nan_cell_of_a_tracked_pose_naming_its_line_and_column(tmp_path, capsys):
    poses = track_csv(tmp_path / "poses.csv", [0, 1, 2])
    lines = poses.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[2].split(",")
    cells[header.index("T12")] = "nan"
    poses.write_text("\n".join([*lines[:2], ",".join(cells), *lines[3:]]) + "\n")
    tra = tmp_path / "rad.tra"
    fails(["export-tra", poses, "--out", tra], capsys, f"{poses}, line 3: frame 1: column T12 is empty or NaN",
          "flagged ok", "missing_frame")
    assert not tra.exists()


def test_export_tra_writes_poor_and_missing_frames_as_untracked_nan_lines_with_a_warning(tmp_path, capsys):
    from drrreg.io.autoscoper import read_tra

    poses = track_csv(tmp_path / "poses.csv", [0, 1, 2, 3], {1: "poor", 2: "missing_frame", 3: "global_fallback"})
    tra = tmp_path / "rad.tra"
    capsys.readouterr()
    assert main(["export-tra", str(poses), "--out", str(tra)]) == 0
    captured = capsys.readouterr()
    got = read_tra(tra)
    assert [p is None for p in got] == [False, True, True, False]
    assert tra.read_text().splitlines()[1] == ",".join(["NaN"] * 16)
    assert (f"drrreg: warning: {poses}: 2 frame(s) of rad flagged poor or missing_frame are written as NaN lines"
            in captured.err)
    assert "wrote 2 pose(s) of rad" in captured.out


def test_export_tra_refuses_an_absurd_frame_number(tmp_path, capsys):
    poses = track_csv(tmp_path / "poses.csv", [0, 100_000_000])
    tra = tmp_path / "rad.tra"
    fails(["export-tra", poses, "--out", tra], capsys, f"{poses}, line 3: frame 100000000", "one line per frame",
          "fix the frame column", absent=["MemoryError"])
    assert not tra.exists()


def test_export_tra_writes_a_register_result_as_one_frame_choosing_its_bone(tmp_path, capsys):
    from drrreg.io.autoscoper import read_tra, write_tra

    rad, uln = world_from_mesh([10, -20, 30], [5.0, -3.0, 80.0], "xyz"), world_from_mesh([1, 2, 3], [4, 5, 6], "xyz")
    one = write_json(tmp_path / "result.json", {"scene": "scene.json", "world_from_mesh": rad.tolist()})
    tra = tmp_path / "r.tra"
    assert main(["export-tra", str(one), "--out", str(tra)]) == 0
    assert tra.read_bytes() == write_tra(tmp_path / "expected.tra", [rad]).read_bytes()
    np.testing.assert_allclose(read_tra(tra)[0], rad, atol=1e-12)
    fails(["export-tra", one, "--bone", "rad", "--out", tmp_path / "x.tra"], capsys,
          f"--bone rad: {one} holds the result of one bone", "leave --bone out")
    bones = {"rad": {"world_from_mesh": rad.tolist()}, "uln": {"world_from_mesh": uln.tolist()}}
    both = write_json(tmp_path / "both.json", {"scene": "scene.json", "bones": bones})
    fails(["export-tra", both, "--out", tmp_path / "x.tra"], capsys, f"{both} holds several bones (rad, uln)",
          "choose one with --bone")
    fails(["export-tra", both, "--bone", "ulnar", "--out", tmp_path / "x.tra"], capsys,
          f"--bone ulnar: not a bone of {both} (its bones: rad, uln)")
    assert main(["export-tra", str(both), "--bone", "uln", "--out", str(tra)]) == 0
    (got,) = read_tra(tra)
    np.testing.assert_allclose(got, uln, atol=1e-12)
    batch = write_json(tmp_path / "batch.json", {"manifest": "m.json", "entries": [
        {"path": "a.json", "out": str(one), "status": "done"}, {"path": "b.json", "out": str(both), "status": "done"}]})
    fails(["export-tra", batch, "--out", tmp_path / "x.tra"], capsys, f"{batch} is a batch output",
          "export one entry's own output")
    fails(["export-tra", write_json(tmp_path / "scene.json", {"views": []}), "--out", tmp_path / "x.tra"], capsys,
          "neither a register result (world_from_mesh)")
    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n")
    fails(["export-tra", other, "--out", tmp_path / "x.tra"], capsys, f"{other} is not a drrreg track CSV",
          "give drrreg track's output", absent=["output file"])
    assert not (tmp_path / "x.tra").exists()


def test_track_refuses_an_overlay_folder_holding_frames_it_would_overwrite(ball_sequence, tmp_path, capsys):
    review = tmp_path / "review"
    review.mkdir()
    for view in ball_sequence["views"]:  # frames named as track names its overlays of them
        (review / f"frame_00000_{view['name']}.png").write_bytes(b"the user's frame")
        view["frames"] = f"review/frame_*_{view['name']}.png"
    sequence = write_json(tmp_path / "sequence.json", ball_sequence)
    fails(["track", sequence, "--out", tmp_path / "p.csv", "--overlay", review, "--quiet"], capsys,
          f"--overlay {review / 'frame_00000_A.png'}: is the input")
    assert (review / "frame_00000_A.png").read_bytes() == b"the user's frame" and not (tmp_path / "p.csv").exists()


# --- resumes of outputs made from other inputs ------------------------------------------------------------------------
TINY = {"search": {"rotation_deg": 3, "translation_mm": 3},
        "optimizer": {"max_evals": 20, "local_max_evals": 10, "restarts": 0}}


@pytest.fixture
def ball_case(tmp_path, renderer):
    """A 64 px biplane scene of a ball, its start at the truth, with tiny budgets (a registration in a second)."""
    trimesh.creation.icosphere(2, radius=30.0).export(tmp_path / "ball.stl")
    truth = world_from_mesh([5, -10, 20], [1, 2, 3])
    return write_case(tmp_path / "case", tmp_path / "ball.stl", load_mesh(tmp_path / "ball.stl"),
                      biplane(1000, 700, 2.0, (64, 64)), truth, truth, renderer, **TINY)


def test_a_batch_resume_registers_again_a_scene_whose_inputs_changed(ball_case, tmp_path, gl_platform, capsys):
    manifest = write_json(tmp_path / "manifest.json", ["case/scene.json"])
    out = tmp_path / "out"
    argv = ["batch", manifest, "--out", out, "--scheduler", "inline", "--quiet", "--platform", gl_platform]

    def run() -> tuple:
        capsys.readouterr()
        assert main([str(a) for a in argv]) == 0
        (entry,) = json.loads((out / "batch.json").read_text())["entries"]
        return entry["status"], capsys.readouterr().err

    assert run()[0] == "done"
    first = (out / "case__scene.json").read_text()
    doc = json.loads(ball_case.read_text())
    ball_case.write_text(json.dumps({**doc, "notes": ["checked"]}, indent=4))  # layout and ignored keys: kept
    assert run() == ("kept", "") and (out / "case__scene.json").read_text() == first
    doc = json.loads(ball_case.read_text())
    doc["optimizer"]["seed"] = 7
    doc["objective"] = {"iou": 1.0}
    doc["initial_pose"]["world_from_mesh"][0][3] += 2.0
    write_json(ball_case, doc)
    status, err = run()
    assert status == "done" and f"{ball_case}: registered again: the document's content" in err, err
    second = json.loads((out / "case__scene.json").read_text())
    assert second["inputs"] != json.loads(first)["inputs"]
    assert run()[0] == "kept"
    trimesh.creation.icosphere(2, radius=31.0).export(tmp_path / "ball.stl")  # a file the scene names
    status, err = run()
    assert status == "done" and f"{tmp_path / 'ball.stl'} (edited) changed" in err and "document" not in err, err
    result = json.loads((out / "case__scene.json").read_text())
    write_json(out / "case__scene.json", {k: v for k, v in result.items() if k != "inputs"})  # an older drrreg's
    status, err = run()
    assert status == "done" and "case__scene.json records no inputs to compare" in err, err


def test_a_batch_entry_failing_in_nlopt_names_the_cause_across_the_process_boundary(ball_case, tmp_path, gl_platform,
                                                                                     capsys):
    doc = json.loads(ball_case.read_text())
    doc["optimizer"]["population"] = 1  # CRS2 needs 7 for 6 DOF: nlopt raises invalid_argument, holding a SWIG object
    write_json(ball_case, doc)
    manifest = write_json(tmp_path / "manifest.json", ["case/scene.json"])
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["batch", str(manifest), "--out", str(out), "--jobs", "1", "--quiet", "--platform", gl_platform]) == 1
    err = capsys.readouterr().err
    (entry,) = json.loads((out / "batch.json").read_text())["entries"]
    assert entry["status"] == "error" and entry["error"].startswith("nlopt.nlopt.invalid_argument"), entry
    assert "in optimize" in entry["traceback"] and "pickle" not in entry["error"] + entry["traceback"]
    assert f"{ball_case}: nlopt.nlopt.invalid_argument" in err and "traceback in" in err and "Traceback" not in err, err


def test_a_track_resume_refuses_rows_of_a_sequence_whose_rig_changed(tmp_path, renderer, gl_platform, capsys):
    from drrreg.track import inputs_path

    trimesh.creation.icosphere(2, radius=30.0).export(tmp_path / "ball.stl")
    poses = np.stack([world_from_mesh([0, 0, k], [k, 0, 0]) for k in range(2)])
    sequence = write_synthetic_sequence(tmp_path / "walk", biplane(1000, 700, 2.0, (64, 64)),
                                        {"ball": (tmp_path / "ball.stl", load_mesh(tmp_path / "ball.stl"))},
                                        {"ball": poses}, renderer, tracking={"max_evals": 20})
    out = tmp_path / "poses.csv"
    argv = ["track", sequence, "--out", out, "--quiet", "--platform", gl_platform]
    assert main([str(a) for a in argv]) == 0
    tracked = out.read_text()
    assert main([str(a) for a in argv]) == 0 and out.read_text() == tracked  # the same inputs: resumed
    doc = json.loads(sequence.read_text())
    doc["views"][0]["fluoroscope"]["source_to_image_mm"] *= 1.2
    write_json(sequence, doc)
    fails(argv, capsys, f"{out}: its 2 frame(s) were tracked from other inputs", "the document's content",
          f"of {sequence} changed since", "give a new --out file", f"delete {out}")
    assert out.read_text() == tracked
    doc["views"][0]["fluoroscope"]["source_to_image_mm"] /= 1.2
    write_json(sequence, doc)
    trimesh.creation.icosphere(2, radius=31.0).export(tmp_path / "ball.stl")
    fails(argv, capsys, "ball.stl (edited)", absent=["document"])
    assert out.read_text() == tracked
    inputs_path(out).unlink()  # a CSV from before inputs were recorded: kept, with a warning
    capsys.readouterr()
    assert main([str(a) for a in argv]) == 0 and out.read_text() == tracked
    assert "no readable record of the inputs" in capsys.readouterr().err and inputs_path(out).exists()


def test_render_poses_removes_the_temporary_folders_a_killed_run_left_and_keeps_a_live_one(ball_scene, tmp_path,
                                                                                            gl_platform):
    import fcntl

    scene = write_json(tmp_path / "scene.json", ball_scene)
    poses = tmp_path / "poses.csv"
    poses.write_text("frame,alpha_deg,beta_deg,gamma_deg,x_mm,y_mm,z_mm\n0,1,2,3,4,5,6\n1,2,3,4,5,6,7\n")
    killed = tmp_path / ".seq.k1ll3d_0.tmp"  # as write_folder names them: a run killed while rendering
    (killed / "A").mkdir(parents=True)
    (killed / "A" / "bone_00000.png").write_bytes(b"half a frame")
    live = tmp_path / ".seq.wr1t1ng0.tmp"  # a run writing it now holds its lock
    live.mkdir()
    other = tmp_path / ".sequel.k1ll3d_0.tmp"  # another output's
    other.mkdir()
    fd = os.open(live, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert main(["render", str(scene), "--poses", str(poses), "--out", str(tmp_path / "seq"),
                     "--platform", gl_platform]) == 0
    finally:
        os.close(fd)
    assert not killed.exists() and live.is_dir() and other.is_dir()
    assert sorted(p.name for p in (tmp_path / "seq" / "A").iterdir()) == ["bone_00000.png", "bone_00001.png"]


# --- YAML scene files ------------------------------------------------------------------------------------------------
def alias_bomb(levels: int = 9) -> str:
    """'Billion laughs' in YAML: each level lists the one before 9 times (9^9 strings from 1.9 KB)."""
    lines = ['l0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    lines += [f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 9)}]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("edit, fragments", [
    (lambda text: "notes:\n\t- indented by a tab\n" + text, ["line 2, column 1", "not valid YAML", "not tabs"]),
    (lambda text: text + "views: [1, 2\n", ["not valid YAML", "expected ','"]),
    (lambda text: text + "notes: !!python/object/apply:os.system [echo hi]\n",
     ["python/object/apply:os.system", "remove the tag"]),
    (lambda text: text + "notes: &start [1, 2]\ntruth: *start\n", ["a YAML alias (*start)", "write the value out"]),
    (lambda text: "notes:\n" + "".join(f"  {line}\n" for line in alias_bomb().splitlines()) + text,
     ["line 3: a YAML alias (*l0)"]),
])
def test_malformed_yaml_scenes_are_named_by_line_quickly(ball_scene, tmp_path, capsys, edit, fragments):
    import time

    import yaml

    scene = tmp_path / "scene.yaml"
    text = yaml.safe_dump(json.loads(json.dumps(ball_scene)), sort_keys=False)
    scene.write_text(text)
    assert load_scene(scene).views.keys() == {"A", "B"}  # the file as written is a scene
    scene.write_text(edit(text))
    start = time.perf_counter()
    fails(["register", scene, "--out", tmp_path / "r.json", "--quiet"], capsys, f"{scene}", *fragments)
    assert time.perf_counter() - start < 5 and not (tmp_path / "r.json").exists()


# --- evaluate ---------------------------------------------------------------------------------------------------------
def test_evaluate_refuses_a_truth_of_another_bone_naming_both(tmp_path, capsys):
    poses = track_csv(tmp_path / "poses.csv", [0, 1, 2])
    truth = {"frames": [0, 1, 2], "world_from_mesh": [world_from_mesh([0, 0, f], [1.0, 2.0, 3.0], "xyz").tolist()
                                                      for f in range(3)]}
    out = tmp_path / "scores.csv"
    fails(["evaluate", poses, write_json(tmp_path / "ulna.json", {"truth": {"ulna": truth}}), "--out", out], capsys,
          poses, "the results are of bone 'rad' and the truth of bone 'ulna'", "give the truth of the same bone")
    assert not out.exists()
    assert main(["evaluate", str(poses), str(write_json(tmp_path / "rad.json", {"truth": {"rad": truth}})),
                 "--out", str(out)]) == 0
    assert out.exists()


# --- Autoscoper trials ------------------------------------------------------------------------------------------------
@pytest.fixture
def autoscoper_trial(tmp_path):
    """A one-camera Autoscoper trial of volume vol/rad.tif (not written): its .cfg."""
    from drrreg.io.cameras import write_mayacam

    pose = world_from_source_looking_at([0.0, -900.0, 0.0], [0.0, 0.0, 0.0], up=(0.0, 0.0, 1.0))
    write_mayacam(tmp_path / "cam01.txt", PerspectiveFluoroscope(6000.0, 1.0, (64, 48), (31.5, 23.5), pose))
    (tmp_path / "frames").mkdir()
    tifffile.imwrite(tmp_path / "frames" / "cam01.0000.tif", np.zeros((48, 64), np.uint8))
    (tmp_path / "vol").mkdir()
    trial = tmp_path / "trial.cfg"
    trial.write_text("mayaCam_csv cam01.txt\nCameraRootDir frames\nVolumeFile vol/rad.tif\nVoxelSize 0.4 0.4 0.6\n")
    return trial


@pytest.mark.parametrize("volume, fragment", [
    (None, "no such file; fix the path"),
    (b"not a TIFF", "cannot be read as a TIFF stack"),
    (np.zeros((5, 6), np.uint16), "a TIFF of 1 page(s)"),
])
def test_import_autoscoper_refuses_a_volume_it_cannot_read(autoscoper_trial, tmp_path, capsys, volume, fragment):
    path = tmp_path / "vol" / "rad.tif"
    if isinstance(volume, bytes):
        path.write_bytes(volume)
    elif volume is not None:
        tifffile.imwrite(path, volume)
    out = tmp_path / "scene.json"
    fails(["import-autoscoper", autoscoper_trial, "--out", out], capsys,
          f"{autoscoper_trial}: VolumeFile 1 of 1 ({path}): {fragment}")
    assert not out.exists()
    tifffile.imwrite(path, np.zeros((3, 5, 6), np.uint16), photometric="minisblack")
    assert main(["import-autoscoper", str(autoscoper_trial), "--out", str(out)]) == 0 and out.exists()


# --- rigs whose views look along one line ----------------------------------------------------------------------------
@pytest.mark.parametrize("argv, fragment", [
    (["--angle", "0.0001"], "views 'A' and 'B' look along beams 0.0001 deg apart"),
    (["--angle", "179.5"], "views 'A' and 'B' look along beams 0.5 deg apart"),
    (["--angle", "90.0001", "--views", "3"], "views 'A' and 'C' look along beams 0.0002 deg apart"),
])
def test_rig_refuses_views_along_one_line(tmp_path, capsys, argv, fragment):
    out = tmp_path / "rig.json"
    fails(["rig", "--sid", "1000", "--sod", "700", "--pixel-spacing", "0.3", "--image-size", "64", "64", *argv,
           "--out", out], capsys, f"--angle {argv[1]}: {fragment}", "depth along the beams is unseen",
          "such as 60 or 90")
    assert not out.exists()


def test_a_scene_of_views_along_one_line_is_warned_of_naming_them(ball_scene, tmp_path, gl_platform, capsys):
    scene = write_json(tmp_path / "scene.json", ball_scene)
    argv = ["render", scene, "--out", tmp_path / "renders", "--platform", gl_platform]
    capsys.readouterr()
    assert main([str(a) for a in argv]) == 0 and "warning" not in capsys.readouterr().err  # 90 deg apart
    close = biplane(1000, 700, 2.0, (64, 64), inter_beam_angle_deg=0.0001)
    for view in ball_scene["views"]:
        view["fluoroscope"] = close[view["name"]].to_dict()
    write_json(scene, ball_scene)
    assert main([str(a) for a in argv[:3] + [tmp_path / "close"] + argv[4:]]) == 0
    err = capsys.readouterr().err
    assert (f"drrreg: warning: {scene}: views 'A' and 'B' look at bone 'bone' along beams 0.0001 deg apart" in err
            and "its depth along the beams is unseen" in err), err


def test_import_autoscoper_reads_initial_tra_files_in_cm_by_columns_and_of_several_volumes(autoscoper_trial, tmp_path,
                                                                                           capsys):
    from drrreg.io.autoscoper import write_tra

    for name in ("rad", "uln"):
        tifffile.imwrite(tmp_path / "vol" / f"{name}.tif", np.zeros((3, 5, 6), np.uint16), photometric="minisblack")
    autoscoper_trial.write_text(autoscoper_trial.read_text() + "VolumeFile vol/uln.tif\nVoxelSize 0.4 0.4 0.6\n")
    rad, uln = world_from_mesh([10, -20, 30], [5.0, -3.0, 800.0], "xyz"), world_from_mesh([1, 2, 3], [4, 5, 6], "xyz")
    cm_columns = write_tra(tmp_path / "rad_cm.tra", [rad], rows=False, length_unit_mm=10.0)
    out = tmp_path / "scene.json"
    base = ["import-autoscoper", autoscoper_trial, "--out", out]

    def initial_poses(*options) -> dict:
        assert main([str(a) for a in [*base, *options]]) == 0
        return {b["name"]: np.array(b["initial_pose"]["world_from_mesh"])
                for b in json.loads(out.read_text())["bones"] if "initial_pose" in b}

    fails([*base, "--initial-tra", f"rad={cm_columns}"], capsys, cm_columns, "line 1", "--tra-order columns")
    got = initial_poses("--initial-tra", f"rad={cm_columns}", "--tra-unit", "cm", "--tra-order", "columns")
    assert got.keys() == {"rad"}
    np.testing.assert_allclose(got["rad"], rad, atol=1e-9)
    both = tmp_path / "all.tra"  # Autoscoper's one file of every volume: their matrices side by side
    both.write_text(",".join(write_tra(tmp_path / f"{n}.tra", [p]).read_text().strip() for n, p in
                             (("rad", rad), ("uln", uln))) + "\n")
    got = initial_poses("--initial-tra", f"uln={both}", f"rad={both}", "--tra-volumes", "2")
    np.testing.assert_allclose(got["rad"], rad, atol=1e-12)
    np.testing.assert_allclose(got["uln"], uln, atol=1e-12)
    fails([*base, "--initial-tra", f"rad={both}", "--tra-volumes", "3"], capsys,
          "--tra-volumes 3: the trial has 2 volume(s) (rad, uln)")
    fails([*base, "--initial-tra", f"rad={both}"], capsys, both, "expected 16 numbers", "got 32")
