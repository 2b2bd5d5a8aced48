"""Same NIfTI, same outputs: two separate processes flatten the same phantom from its
NIfTI files with the default (lattice) mesher and must agree bit for bit, from the mesh
to the flat image."""
import hashlib
import os
import subprocess
import sys

import nibabel as nib
import numpy as np
import pytest

pytestmark = pytest.mark.slow

ARRAYS = ("flat_image.nii.gz", "flat_labels.nii.gz", "flat_mask.nii.gz", "coords.nii.gz")


def _digest(folder):
    h = {}
    with np.load(os.path.join(folder, "mesh.npz")) as z:
        h["mesh.npz"] = hashlib.sha256(z["verts"].tobytes() + z["tets"].tobytes()).hexdigest()
    for name in ARRAYS:
        data = np.asarray(nib.load(os.path.join(folder, name)).dataobj)
        h[name] = hashlib.sha256(np.ascontiguousarray(data).tobytes()).hexdigest()
    return h


def test_two_processes_give_identical_outputs(tmp_path):
    from torch_flatten import phantoms
    files = phantoms.write_phantom(phantoms.make_phantom("saddle", seed=3, scale=0.55,
                                                         voxel_size=(2.0, 2.0, 4.0)),
                                   str(tmp_path / "in"), "s", surroundings=True)
    outs = []
    for run in ("a", "b"):
        out = tmp_path / run
        r = subprocess.run([sys.executable, "-m", "torch_flatten", files["seg"], "--image",
                            files["image"], "--out", str(out), "--tets", "2000",
                            "--no-preview", "--quiet"], capture_output=True, text=True)
        assert r.returncode in (0, 3), r.stderr
        outs.append(_digest(out))
    assert outs[0] == outs[1]
