"""Garment templates on the canonical body and cloth material presets."""
from cha_core.avatar.materials import (HOOD_RANGES, MATERIAL_PRESETS, Material, ParameterRange,
                                       sample_material)
from cha_core.garments.templates import (GARMENT_LAYERS, GARMENT_TYPES, GarmentBody, GarmentSize,
                                         make_garment, sample_size, transfer_skin_weights)

__all__ = ["GARMENT_LAYERS", "GARMENT_TYPES", "HOOD_RANGES", "MATERIAL_PRESETS", "GarmentBody",
           "GarmentSize", "Material", "ParameterRange", "make_garment", "sample_material",
           "sample_size", "transfer_skin_weights"]
