"""File formats: scenes, sequences, manifests, images, cameras, volumes and safe writing.

Every file drrreg reads or writes goes through this package, so a format is
defined once:

- `drrreg.io.files`: the one atomic-write / durable-append implementation
  that every writer uses (`write_atomic`, `write_text`, `write_json`,
  `append_text`, `check_writable`), and `read_text`, which names a text
  input that is not UTF-8.
- `drrreg.io.scene`: scene files (`load_scene`, `scene_dict`) and the keys of
  their registration sections (`registration_options`).
- `drrreg.io.sequence`: the sequence files of `drrreg.track` (`read_sequence`).
- `drrreg.io.images`: images, masks, soft masks, outline CSVs and the target
  files of a view (`read_image`, `read_mask`, `read_soft_mask`,
  `read_outline_csv`, `write_outline_csv`, `write_mask`, `read_target_file`,
  `read_view_targets`); sizes checked from the files' headers.
- `drrreg.io.cameras`: XMALab DLT, Autoscoper MayaCam and VTKCam, calibration
  points and calibrated fluoroscopes.
- `drrreg.io.autoscoper`: Autoscoper trials (``.cfg``) as scene dictionaries,
  and its ``.tra`` pose files.
- `drrreg.io.dicom`: DICOM images and their geometry tags (header alone:
  `read_dicom_geometry`).
- `drrreg.io.landmarks`: anatomical landmarks picked in the views (pixels) and
  on the bone model (mm), for ``drrreg init`` (`read_landmarks_2d`,
  `read_landmarks_3d`).

The modules are imported by name (``from drrreg.io.scene import load_scene``):
this package imports none of them, so the lowest stages can write through
`drrreg.io.files` without importing the scene format.
"""
