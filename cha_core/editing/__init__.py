"""Clothing editing (CHA Fig. 10): virtual try-on (swap_garment), resize_garment, change_material,
apply_edit (the avatar store's /avatar_edit commands)."""
from cha_core.editing.operations import (EDIT_OPS, apply_edit, change_material, describe_garments, find_garment,
                                         resize_garment, swap_garment)

__all__ = ["EDIT_OPS", "apply_edit", "change_material", "describe_garments", "find_garment", "resize_garment",
           "swap_garment"]
