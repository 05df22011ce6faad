"""Cross-checks of the cloth solver: an independent newton reference, a solver sweep, `cha bench physics`."""
from cha_bench.physics.newton_reference import (NewtonConfig, NewtonMaterial, NewtonReference,
                                                flattened_panels, newton_material)

__all__ = ["NewtonConfig", "NewtonMaterial", "NewtonReference", "flattened_panels", "newton_material"]
