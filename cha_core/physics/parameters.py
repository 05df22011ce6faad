"""Material parameters as per-batch tensors (from cha_core.garments materials)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from cha_core.avatar.materials import Material
from cha_core.physics.checks import check_finite


@dataclass(frozen=True)
class ClothParameters:
    """Per-batch material, each (B,) (or (1,) broadcast over the batch), SI units:
    lame_mu, lame_lambda Pa; bending_stiffness N m; density kg/m²; thickness m."""

    lame_mu: torch.Tensor
    lame_lambda: torch.Tensor
    bending_stiffness: torch.Tensor
    density: torch.Tensor
    thickness: torch.Tensor

    def __post_init__(self) -> None:
        for name in ("lame_mu", "lame_lambda", "bending_stiffness", "density", "thickness"):
            value = getattr(self, name)
            if value.ndim != 1:
                raise ValueError(f"{name} must have shape (B,), got {tuple(value.shape)}")
            check_finite(name, value)
            if bool((value < 0).any()):
                raise ValueError(f"{name} must be >= 0")

    @classmethod
    def from_materials(cls, materials: Material | list[Material], dtype: torch.dtype = torch.float64
                       ) -> "ClothParameters":
        """Stack one Material per batch element (no range check: the hard cases use 0 and huge
        stiffness on purpose; Material.validate() checks the HOOD ranges where needed)."""
        materials = [materials] if isinstance(materials, Material) else list(materials)

        def column(key: str) -> torch.Tensor:
            return torch.tensor([getattr(m, key) for m in materials], dtype=dtype)

        return cls(column("lame_mu"), column("lame_lambda"), column("bending_stiffness"),
                   column("density"), column("thickness"))

    def to(self, dtype: torch.dtype) -> "ClothParameters":
        return ClothParameters(self.lame_mu.to(dtype), self.lame_lambda.to(dtype),
                               self.bending_stiffness.to(dtype), self.density.to(dtype),
                               self.thickness.to(dtype))
