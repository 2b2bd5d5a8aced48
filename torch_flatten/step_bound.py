"""The flip-free step bound: the pure-torch reference.

Moving the vertices along a direction ``P`` changes the signed volume of tet ``k`` as the
cubic ``det(X_k B + t P_k B) = d0 + d1 t + d2 t^2 + d3 t^3`` (Smith & Schaefer 2015).  The
largest step that keeps every tet positively oriented on ``[0, t)`` is the smallest
positive root.  Degenerate cubics (``d3`` or more vanishing) are handled without case
splits by solving for ``u = 1/t``: ``u^3 + (d1/d0) u^2 + (d2/d0) u + d3/d0 = 0`` is monic,
its largest real root ``u*`` gives ``t = 1/u*``, and ``u* <= 0`` means no positive root
(``t = inf``).  Everything is computed in float64.
"""
from __future__ import annotations

import math

import torch

from .symmetric_dirichlet import adjugate3, det3, edge_matrices

__all__ = ["det_cubic_coefficients", "largest_real_root_monic_cubic",
           "smallest_positive_root", "flip_free_step_reference"]


def det_cubic_coefficients(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Coefficients of ``det(A + t B)`` for (K, 3, 3) matrices.

    Returns
    -------
    (K, 4) tensor ``[d0, d1, d2, d3]`` with ``det(A + tB) = d0 + d1 t + d2 t^2 + d3 t^3``;
    ``d1 = tr(adj(A) B)``, ``d2 = tr(adj(B) A)``.
    """
    d0 = det3(a)
    d3 = det3(b)
    d1 = (adjugate3(a).transpose(-1, -2) * b).sum((-1, -2))
    d2 = (adjugate3(b).transpose(-1, -2) * a).sum((-1, -2))
    return torch.stack([d0, d1, d2, d3], dim=-1)


def _polish(u, c1, c2, c3, steps=2):
    """Guarded Newton steps on ``u^3 + c1 u^2 + c2 u + c3`` (kept only if |f| drops)."""
    for _ in range(steps):
        f = ((u + c1) * u + c2) * u + c3
        df = (3.0 * u + 2.0 * c1) * u + c2
        un = u - f / torch.where(df != 0, df, torch.ones_like(df))
        fn = ((un + c1) * un + c2) * un + c3
        u = torch.where((df != 0) & torch.isfinite(un) & (fn.abs() < f.abs()), un, u)
    return u


def largest_real_root_monic_cubic(c1, c2, c3):
    """Largest real root of ``u^3 + c1 u^2 + c2 u + c3`` (elementwise, closed form).

    Cardano for one real root, the trigonometric form for three, then guarded Newton
    steps to polish cancellation.  Near a double root (discriminant ~ 0) rounding can
    make the pair complex; the double-root candidate ``-w/2`` is then kept if it is a
    root to rounding, so a tangent (touching) root is never missed.
    """
    p = c2 - c1 * c1 / 3.0
    q = 2.0 * c1 ** 3 / 27.0 - c1 * c2 / 3.0 + c3
    disc = (q / 2.0) ** 2 + (p / 3.0) ** 3
    # One real root (disc >= 0): numerically stable Cardano.
    sq = torch.sqrt(torch.clamp(disc, min=0.0))
    s = torch.where(q >= 0, -torch.ones_like(q), torch.ones_like(q))
    a = s * torch.pow(q.abs() / 2.0 + sq, 1.0 / 3.0)
    b = torch.where(a != 0, -p / (3.0 * torch.where(a != 0, a, torch.ones_like(a))),
                    torch.zeros_like(a))
    w_one = a + b
    # Three real roots (disc < 0 implies p < 0): the largest is the k = 0 branch.
    pn = torch.clamp(p, max=0.0)
    m = 2.0 * torch.sqrt(-pn / 3.0)
    arg = torch.where(pn < 0, 3.0 * q / (pn * torch.where(m != 0, m, torch.ones_like(m))),
                      torch.zeros_like(q))
    theta = torch.acos(torch.clamp(arg, -1.0, 1.0))
    w_three = m * torch.cos(theta / 3.0)
    u = _polish(torch.where(disc >= 0, w_one, w_three) - c1 / 3.0, c1, c2, c3)
    # Double-root candidate when the discriminant is zero to rounding.
    near = (disc >= 0) & (disc <= DOUBLE_ROOT_EPS * ((q / 2.0) ** 2 + (p / 3.0).abs() ** 3))
    u2 = _polish(-0.5 * w_one - c1 / 3.0, c1, c2, c3, steps=4)
    f2 = ((u2 + c1) * u2 + c2) * u2 + c3
    size = u2.abs() ** 3 + (c1 * u2 * u2).abs() + (c2 * u2).abs() + c3.abs()
    take = near & (f2.abs() <= 1e-8 * size) & (u2 > u)
    return torch.where(take, u2, u)


# Relative discriminant below which a double root is looked for.
DOUBLE_ROOT_EPS = 1e-8


def smallest_positive_root(coeffs: torch.Tensor) -> torch.Tensor:
    """Smallest positive root of ``d0 + d1 t + d2 t^2 + d3 t^3`` with ``d0 > 0``.

    Parameters
    ----------
    coeffs : (K, 4) float64 tensor ``[d0, d1, d2, d3]``.

    Returns
    -------
    (K,) float64: the root, ``inf`` when none is positive, ``0`` where ``d0 <= 0``.
    """
    d0 = coeffs[:, 0]
    safe = torch.where(d0 > 0, d0, torch.ones_like(d0))
    c1, c2, c3 = coeffs[:, 1] / safe, coeffs[:, 2] / safe, coeffs[:, 3] / safe
    u = largest_real_root_monic_cubic(c1, c2, c3)
    # A root within rounding of u = 0 is t = inf: a linear or quadratic det whose roots
    # are all negative leaves u = 0 as a double root, found only to ~sqrt(eps).  Roots
    # beyond 1e7 natural scales thus count as none; no step comes near them.
    positive = u > ROOT_EPS * (c1.abs() + c2.abs().sqrt() + c3.abs().pow(1.0 / 3.0))
    t = torch.where(positive, 1.0 / torch.where(u > 0, u, torch.ones_like(u)),
                    torch.full_like(u, math.inf))
    return torch.where(d0 > 0, t, torch.zeros_like(t))


# Relative size below which a root u = 1/t counts as zero (t beyond 1e7 natural scales).
ROOT_EPS = 1e-7


def flip_free_step_reference(verts, direction, tets):
    """Per-tet largest flip-free step along ``direction``.

    Parameters
    ----------
    verts, direction : (N, 3) float tensors (any float dtype; computed in float64).
    tets : (K, 4) int64 tensor of positively oriented tets.

    Returns
    -------
    (K,) float64 tensor: ``sup{t : det(X_k B + s P_k B) > 0 for all s in [0, t)}``.
    """
    a = edge_matrices(verts.double(), tets)
    b = edge_matrices(direction.double(), tets)
    return smallest_positive_root(det_cubic_coefficients(a, b))
