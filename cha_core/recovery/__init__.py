"""Cloth recovery (CHA Sec. III-C): rest-state garment templates.

- `rest_state` (Eq. 9–13): static recovery of a reconstructed garment's rest state;
  recover_avatar runs the recovery stage over a separated avatar.
- `edge_collapse`: remeshing by edge collapse with the paper's cost C = L × K.
"""
from cha_core.recovery.edge_collapse import EdgeCollapseConfig, EdgeCollapseResult, collapse_edges
from cha_core.recovery.rest_state import (AvatarRecoveryConfig, GarmentRecoveryReport, RecoveryConfig,
                                          RecoveryResult, clean_mesh, recover_avatar, recover_garment,
                                          recover_rest_state, wrinkle_energy)

__all__ = ["AvatarRecoveryConfig", "EdgeCollapseConfig", "EdgeCollapseResult", "GarmentRecoveryReport",
           "RecoveryConfig", "RecoveryResult", "clean_mesh", "collapse_edges", "recover_avatar", "recover_garment",
           "recover_rest_state", "wrinkle_energy"]
