"""A small bent slab and its FlattenEnergy (template targets +-0.8 on its outer layers,
optionally with a fitted h), shared by the local-solve and Newton-system tests."""
import numpy as np

from torch_flatten.energy import FlattenEnergy
from torch_flatten.phantoms import curved_slab_mesh


def box_mesh(semi_axes=(20.0, 14.0), half_thickness=4.0):
    """A small bent slab (a few hundred tets): ``(verts, tets)``."""
    v, t, _ = curved_slab_mesh(shape="bowl", semi_axes=semi_axes,
                               half_thickness=half_thickness, spacing=4.0, layers=2)
    return v, t


def slab_energy(fit_h, n_meshes=1, **mesh):
    """``n_meshes`` copies of :func:`box_mesh` (``mesh``: its arguments) in one energy."""
    parts = []
    for _ in range(n_meshes):
        verts, tets = box_mesh(**mesh)
        z = verts[:, 2]
        target = np.where(z > z.mean(), 1.0, -1.0) * 0.8
        weight = np.where(np.abs(z - z.mean()) > 0.4 * np.ptp(z), 0.05, 0.0)
        part = {"rest": verts, "tets": tets, "tet_weight": np.full(len(tets), 1.0 / len(tets)),
                "target": target, "vert_weight": weight}
        if fit_h:
            part.update(fit_h=True, h0=0.8, side_sign=np.sign(target) * (weight > 0))
        parts.append(part)
    return FlattenEnergy.concatenate(parts)
