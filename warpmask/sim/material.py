"""The cushion's material (paper Sec. 4.1): silicone, linear elastic by default.

Moduli in MPa (N/mm^2).  The fit's elastic energy is the linear ``1/2 (x - X)^T K (x - X)``
(Eq. 8) or, with :attr:`MaterialModel.NEO_HOOKEAN`, a compressible Neo-Hookean energy with the
same small-strain moduli (:mod:`warpmask.kernels.neohookean`).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class MaterialModel(Enum):
    LINEAR = "linear"
    NEO_HOOKEAN = "neo-hookean"


class ElasticHessian(Enum):
    """The elastic part of a Neo-Hookean Newton step's matrix (the linear model's is always K).

    ``REST_STIFFNESS``: K, positive definite, but far from H(x) where the cushion's flap turns
    (K resists a rotation that costs no energy), so Newton crawls; ``PROJECTED``: H+(x), each tet's
    Hessian with its negative eigenvalues clamped at 0 (positive semi-definite, H(x) itself where
    that is); ``EXACT``: H(x), which may be indefinite far from the equilibrium.
    """

    REST_STIFFNESS = "rest-stiffness"
    PROJECTED = "projected"
    EXACT = "exact"


@dataclass(kw_only=True, frozen=True)
class Material:
    """Cushion material: Young's modulus [MPa] and Poisson ratio (silicone, paper Sec. 4.1)."""

    young: float = 1.11
    poisson: float = 0.49
    model: MaterialModel = MaterialModel.LINEAR
