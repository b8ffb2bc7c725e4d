"""bucketfill.models: the heteroscedastic GP (VHGPR), its homoscedastic baseline, bundles."""

from .gp import VHGPR, HomoscedasticGP, LatentMoments, data_sha256
from .likelihood import VHGPRLikelihood, VHGPRMarginalLogLikelihood
from .settings import NumericalSettings

__all__ = [
    "VHGPR",
    "HomoscedasticGP",
    "LatentMoments",
    "NumericalSettings",
    "VHGPRLikelihood",
    "VHGPRMarginalLogLikelihood",
    "data_sha256",
]
