"""The errors torch_flatten raises on purpose, in one place.

- :class:`InputError`: a user's file (or output location) that cannot be used; names the
  path.  The command lines print ``torch-flatten: error: <path>: <problem>``, exit 2.
- :class:`OutputDirError`: the output folder cannot be used (an :class:`InputError`).
- :class:`ArgumentError`: a bad argument to a public function (``lam``, ``max_iter``,
  ``device``, labels, ...); names the argument and the allowed range.  Exit 2.
- :class:`MeshError`: a tetrahedral mesh that cannot be flattened;
  :class:`SideLabelError`, one whose fetal and maternal sides cannot be told apart.

All are ``ValueError`` subclasses, so ``except ValueError`` keeps working.
"""
from __future__ import annotations

__all__ = ["InputError", "OutputDirError", "ArgumentError", "MeshError", "SideLabelError"]


class InputError(ValueError):
    """A user's input file that cannot be used; ``path`` names it, ``problem`` says why.

    ``str(err)`` is ``"<path>: <problem>"``.
    """

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class OutputDirError(InputError):
    """The output folder cannot be used (not empty without force, a file, ...)."""


class ArgumentError(ValueError):
    """A bad argument value; ``name`` is the argument, ``str(err)`` says the allowed range.

    ``str(err)`` is ``"<name>: <problem>"``.
    """

    def __init__(self, name: str, problem: str):
        self.name = str(name)
        self.problem = problem
        super().__init__(f"{self.name}: {problem}")


class MeshError(ValueError):
    """A tetrahedral mesh that cannot be flattened (the message says why)."""


class SideLabelError(MeshError):
    """The boundary could not be split into a fetal and a maternal side.

    ``cut_share`` is the share of the boundary area cut by the field of view (0 when the
    placenta lies wholly inside it), so a caller can tell a clipped scan from a bad mesh.
    """

    def __init__(self, message: str, cut_share: float = 0.0):
        self.cut_share = float(cut_share)
        super().__init__(message)
