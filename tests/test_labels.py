"""The label codes of torch_flatten.labels against the documented output contract."""
import os
import re

import numpy as np

from torch_flatten import labels as L
from torch_flatten.resample import boundary_face_labels, label_template_voxels

DOCS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs",
                    "outputs.md")


def test_voxel_labels_match_docs_outputs():
    # docs/outputs.md: "| `flat_labels.nii.gz` | template | uint8: 1 fetal, 2 maternal, ..."
    with open(DOCS) as fh:
        row = next(line for line in fh if line.startswith("| `flat_labels.nii.gz`"))
    documented = {name: int(code) for code, name in re.findall(r"(\d) (\w+)", row)}
    assert documented == L.VOXEL_LABELS
    assert len(set(L.VOXEL_LABELS.values())) == 5


def test_template_voxels_carry_the_voxel_codes():
    # One tet, all four vertices fetal except vertex 3 (maternal): its four faces are one
    # fetal face (0, 1, 2) and three mixed (rim) faces.
    verts = np.array([[0, 0, 0], [4, 0, 0], [0, 4, 0], [0, 0, 4]], float)
    tets = np.array([[0, 1, 2, 3]])
    vlab = np.array([L.FETAL, L.FETAL, L.FETAL, L.MATERNAL])
    faces, flab = boundary_face_labels(tets, vlab)
    fetal = [sorted(f) == [0, 1, 2] for f in faces.tolist()]
    assert flab[fetal].tolist() == [L.VOXEL_FETAL]
    assert set(flab[~np.array(fetal)].tolist()) == {L.VOXEL_RIM}
    # Near the fetal face (z = 0.1), near the rim face x = 0 (x = 0.1), and deep inside.
    pts = np.array([[1.0, 1.0, 0.1], [0.1, 1.0, 1.5], [0.9, 0.9, 0.9]])
    got = label_template_voxels(pts, verts, tets, vlab, spacing=0.5)
    assert got.tolist() == [L.VOXEL_FETAL, L.VOXEL_RIM, L.VOXEL_INTERIOR]
