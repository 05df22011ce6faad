"""Evaluation metrics of Table I: ε_g (Chamfer), ε_e (frame energy), ε_c (collision rate, GAPS
and HOOD definitions), max penetration depth and strain percentiles."""
from cha_core.metrics.chamfer import chamfer_distance
from cha_core.metrics.energy import frame_energy
from cha_core.metrics.penetration import (HOOD_THRESHOLD_M, collision_rate_gaps, collision_rate_hood,
                                          max_penetration_depth, signed_distances)
from cha_core.metrics.strain import principal_stretch, strain_percentiles

__all__ = ["HOOD_THRESHOLD_M", "chamfer_distance", "collision_rate_gaps", "collision_rate_hood",
           "frame_energy", "max_penetration_depth", "principal_stretch", "signed_distances",
           "strain_percentiles"]
