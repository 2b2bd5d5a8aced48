"""Label codes, defined once: the solver's vertex labels and the voxel values of
``flat_labels.nii.gz`` (docs/outputs.md).

The two differ on purpose: a vertex is interior (0) unless it lies on the boundary, while
a template voxel is outside (0) unless the flattened mesh covers it, and covered voxels
away from every boundary face are interior (4).
"""
from __future__ import annotations

__all__ = ["INTERIOR", "FETAL", "MATERNAL", "RIM", "VOXEL_OUTSIDE", "VOXEL_FETAL",
           "VOXEL_MATERNAL", "VOXEL_RIM", "VOXEL_INTERIOR", "VOXEL_LABELS"]

# Vertex labels of FlattenResult.labels (the template term's sides, Eq. 3).
INTERIOR, FETAL, MATERNAL, RIM = 0, 1, 2, 3

# Voxel values of flat_labels.nii.gz.
VOXEL_OUTSIDE, VOXEL_FETAL, VOXEL_MATERNAL, VOXEL_RIM, VOXEL_INTERIOR = 0, 1, 2, 3, 4
VOXEL_LABELS = {"outside": VOXEL_OUTSIDE, "fetal": VOXEL_FETAL, "maternal": VOXEL_MATERNAL,
                "rim": VOXEL_RIM, "interior": VOXEL_INTERIOR}
