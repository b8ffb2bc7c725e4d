"""bucketfill.models: the heteroscedastic GP (VHGPR), its sparse variant for large data
(SparseVHGPR), its homoscedastic baseline, bundles."""

from .gp import VHGPR, HomoscedasticGP, LatentMoments, data_sha256
from .likelihood import (
    HeteroscedasticGaussianLikelihood,
    VHGPRLikelihood,
    VHGPRMarginalLogLikelihood,
)
from .settings import NumericalSettings
from .sparse import SparseSettings, SparseVHGPR

__all__ = [
    "VHGPR",
    "HeteroscedasticGaussianLikelihood",
    "HomoscedasticGP",
    "LatentMoments",
    "NumericalSettings",
    "SparseSettings",
    "SparseVHGPR",
    "VHGPRLikelihood",
    "VHGPRMarginalLogLikelihood",
    "data_sha256",
]
