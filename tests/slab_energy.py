"""A small bent slab and its FlattenEnergy (template targets +-0.8 on its outer layers,
optionally with a fitted h), and the dense Newton matrix of such an energy, shared by the
local-solve, Newton-system and compiled-CG tests."""
import numpy as np
import torch

from torch_flatten.energy import FlattenEnergy
from torch_flatten.phantoms import curved_slab_mesh
from torch_flatten.symmetric_dirichlet import sd_hessian_vector_reference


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


def dense_hessian(e, frames, fixed):
    """The Hessian over the free coordinates (all but the vertices ``fixed``), column by
    column from the matrix-free product: the reference HVP of ``frames`` plus the template
    operator.  Returns ``(matrix, dofs)``, ``dofs`` the free flattened coordinates."""
    n = e.n_verts
    free = np.setdiff1d(np.arange(n), np.asarray(fixed))
    dofs = (free[:, None] * 3 + np.arange(3)).reshape(-1)
    cols = []
    for i in dofs:
        v = torch.zeros(n * 3, dtype=torch.float64)
        v[i] = 1.0
        v = v.reshape(n, 3)
        cols.append((sd_hessian_vector_reference(v, e.tets, *frames)
                     + e.template_hessian_vector(v)).reshape(-1)[dofs])
    return torch.stack(cols, 1).numpy(), dofs


def solve_from(e, x0, direction, tol=1e-9, max_steps=100, **options):
    """A :class:`~torch_flatten.optim.FlipFreeGD` solve of ``e`` from ``x0`` along
    ``direction`` (``options``: the optimizer's), stepped until no mesh is active:
    ``(optimizer, positions)``."""
    from torch_flatten.optim import FlipFreeGD, energy_closure
    x = x0.clone().requires_grad_(True)
    opt = FlipFreeGD([x], e.tets, direction, energy=e, tol=tol, **options)
    closure = energy_closure(e, x)
    for _ in range(max_steps):
        opt.step(closure)
        if not bool(opt.active.any()):
            break
    return opt, x.detach()
