"""Synthetic data with known truth: registration cases, sequences, fluoroscopy and calibration images.

For tests, benchmarks and demonstrations; each maker takes a seed where it
draws random numbers.

Modules
-------
`drrreg.synthetic.cases`
    `write_case`: target files (mask, outline or DRR-like image per view) and
    a scene file of a mesh at a known pose.
`drrreg.synthetic.sequences`
    `write_synthetic_sequence`: per-frame masks and a sequence file of bones
    moving along known poses.
`drrreg.synthetic.fluoroscopy`
    `simulate_fluoroscopy`: an in-vivo-like image (overlapping bones, soft
    tissue, quantum noise, blur, intensifier distortion, 8 bits) and a user's
    nominal geometry.
`drrreg.synthetic.plates`
    `bead_plate_image`, `line_grid_image`: calibration images seen through a
    known distortion.
`drrreg.synthetic.ct`
    `phantom_ct`: a CT volume of a phantom bone in soft tissue, with another
    bone and ribs (`PhantomCT`: the volume and each voxel's structure);
    `target_model`: the target bone's volume and mesh as a user would make
    them from that CT.
"""

from .cases import TARGET_KINDS, write_case
from .ct import (
    MU_CANCELLOUS_PER_MM,
    MU_CORTICAL_PER_MM,
    MU_FAT_PER_MM,
    MU_MARROW_PER_MM,
    MU_MUSCLE_PER_MM,
    STRUCTURES,
    PhantomCT,
    phantom_ct,
    target_model,
)
from .fluoroscopy import SimulatedImage, nominal_geometry, simulate_fluoroscopy, soft_tissue_body
from .plates import bead_plate_image, line_grid_image
from .sequences import write_synthetic_sequence

__all__ = [
    "MU_CANCELLOUS_PER_MM",
    "MU_CORTICAL_PER_MM",
    "MU_FAT_PER_MM",
    "MU_MARROW_PER_MM",
    "MU_MUSCLE_PER_MM",
    "STRUCTURES",
    "PhantomCT",
    "SimulatedImage",
    "TARGET_KINDS",
    "bead_plate_image",
    "line_grid_image",
    "nominal_geometry",
    "phantom_ct",
    "simulate_fluoroscopy",
    "soft_tissue_body",
    "target_model",
    "write_case",
    "write_synthetic_sequence",
]
