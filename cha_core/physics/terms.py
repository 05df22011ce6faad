"""Which terms of the incremental potential a solve includes (the per-term switches).

"Simulate only the effects a scene calls for": a term switched off is left out of the energy,
its gradient and its Hessian, so the solver finds the exact minimiser of the remaining
potential. Without inertia the step is a quasi-static equilibrium (the effects planner's static
update); the solver then regularises its Newton matrix (never the energy) with M/Δt².
"""
from __future__ import annotations

from dataclasses import dataclass, fields

TERM_NAMES = ("inertia", "strain", "bending", "gravity", "collision", "friction", "separation")


@dataclass(frozen=True)
class EnergyTerms:
    """On/off switch per term: inertia (Eq. 15), strain (Eq. 16), bending (Eq. 10), gravity
    (Eq. 11), collision with the body (Eq. 12), lagged Coulomb friction against the body
    (cha_core.physics.coulomb; it acts only with collision on, whose normal force it scales),
    garment-garment separation (Eq. 20)."""

    inertia: bool = True
    strain: bool = True
    bending: bool = True
    gravity: bool = True
    collision: bool = True
    friction: bool = True
    separation: bool = True

    def validate(self) -> None:
        for term in fields(self):
            if not isinstance(getattr(self, term.name), bool):
                raise ValueError(f"EnergyTerms.{term.name} must be a bool, got {getattr(self, term.name)!r}")

    def enabled(self) -> tuple[str, ...]:
        """Names of the terms that are on, in TERM_NAMES order."""
        return tuple(name for name in TERM_NAMES if getattr(self, name))

    @classmethod
    def only(cls, *names: str) -> "EnergyTerms":
        """Just the named terms on, e.g. EnergyTerms.only("strain", "bending", "gravity", "collision")."""
        unknown = set(names) - set(TERM_NAMES)
        if unknown:
            raise ValueError(f"unknown terms {sorted(unknown)}; terms are {TERM_NAMES}")
        return cls(**{name: name in names for name in TERM_NAMES})

    @classmethod
    def from_dict(cls, values: dict[str, bool]) -> "EnergyTerms":
        """From {term: bool}; terms not given stay on."""
        unknown = set(values) - set(TERM_NAMES)
        if unknown:
            raise ValueError(f"unknown terms {sorted(unknown)}; terms are {TERM_NAMES}")
        terms = cls(**values)
        terms.validate()
        return terms
