"""`cha bench friction`: how far the reference solver's garments slide with and without Coulomb friction.

One held-out subject (the first held-out seed) wears the garments (default: pants) on a held-out
clip; each garment is resampled to --vertices vertices and starts as in `cha bench dynamics` (its
skinned first frame pushed 4 mm clear of the body, with the body's initial velocity). The
reference solver (the dynamics bench's reference settings) runs it once per friction coefficient
μ (default 0 and 0.3). Drift is the vertex distance from the skinned garment (mm), which moves
with the body and does not slide: mean over vertices, then mean over frames and at the last
frame, and the mean downward offset (mm, + = below the skinned garment: a garment sliding down).
Prints the table and writes out/bench/friction.png (drift per frame).

    cha bench friction [--garments pants] [--frames 20] [--vertices 400] [--mu 0,0.3] [--clip NAME]
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from cha_bench.dynamics.bench import FIRST_HELD_OUT_SEED, BenchConfig, outfit_case, reference_rollout
from cha_core.plotting import saved_figure
from cha_core.physics.coulomb import SKIN_FRICTION_COEFFICIENT
from cha_core.dynamics.sequences import HELD_OUT_CLIPS


def drift_per_frame(positions: np.ndarray, skinned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean vertex distance (T,) and mean downward offset along −y (T,) of positions (T, V, 3)
    from the skinned garment (T, V, 3), both mm."""
    distance = 1e3 * np.linalg.norm(positions - skinned, axis=2).mean(axis=1)
    below = 1e3 * (skinned[..., 1] - positions[..., 1]).mean(axis=1)
    return distance, below


def plot(curves: dict[str, np.ndarray], dt: float, path: Path, title: str) -> None:
    with saved_figure(path, figsize=(7, 4), dpi=130) as (figure, axis):
        for label, values in curves.items():
            axis.plot(np.arange(len(values)) * dt, values, label=label)
        axis.set_xlabel("time (s)")
        axis.set_ylabel("drift from the skinned garment (mm)")
        axis.set_title(title, fontsize=9)
        axis.grid(True, alpha=0.3)
        axis.legend(fontsize=8)


def main(argv: list[str] | None = None) -> int:
    from cha_core.body.anny_backend import AnnyBody
    from cha_core.data import make_subject
    from cha_core.motion.library import list_clips

    parser = argparse.ArgumentParser(prog="cha bench friction", description=__doc__.splitlines()[0])
    parser.add_argument("--garments", default="pants", help="garment types worn together, comma separated")
    parser.add_argument("--clip", default=None, help="motion clip (default: the first held-out clip installed)")
    parser.add_argument("--frames", type=int, default=20, help="clip frames simulated")
    parser.add_argument("--vertices", type=int, default=400, help="vertex budget per garment")
    parser.add_argument("--mu", default=f"0,{SKIN_FRICTION_COEFFICIENT:g}", help="friction coefficients, comma separated")
    parser.add_argument("--out", default="out/bench", help="output folder for friction.png")
    args = parser.parse_args(argv)
    clip = args.clip or next(name for name in HELD_OUT_CLIPS if name in list_clips())
    coefficients = [float(value) for value in args.mu.split(",")]
    garments = tuple(args.garments.split(","))
    subject = make_subject(FIRST_HELD_OUT_SEED, f"bench-{FIRST_HELD_OUT_SEED}", outfit=garments, anny=AnnyBody())
    outfit = outfit_case(f"subject {FIRST_HELD_OUT_SEED}", subject.avatar, clip, args.frames, args.vertices)
    base = BenchConfig().reference
    header = (f"{'garment':<10} {'verts':>6} {'mu':>5} {'drift mm':>9} {'end mm':>8} {'below mm':>9} "
              f"{'end below':>10} {'ms/frame':>9}")
    lines, curves = [header, "-" * len(header)], {}
    for case in outfit.garments:
        for mu in coefficients:
            started = time.perf_counter()
            positions, ms = reference_rollout(case, replace(base, friction_coefficient=mu), progress=True)
            distance, below = drift_per_frame(positions, case.skinned[:len(positions)])
            curves[f"{case.garment_type} mu={mu:g}"] = distance
            lines.append(f"{case.garment_type:<10} {case.scene.vertex_count:>6} {mu:>5.2f} {distance[1:].mean():>9.1f} "
                         f"{distance[-1]:>8.1f} {below[1:].mean():>9.1f} {below[-1]:>10.1f} {ms:>9.0f}")
            print(f"  {case.garment_type} mu={mu:g}: {time.perf_counter() - started:.0f} s", flush=True)
    print(f"reference solver drift from the skinned garment: {outfit.label} on {clip}, "
          f"{len(outfit.body_vertices) - 1} frames at {1 / outfit.dt:.0f} fps; reference tol={base.tolerance:g} "
          f"it<={base.max_iterations}; drift = mean vertex distance (frames 1..T), below = mean offset along -y")
    print("\n".join(lines))
    path = Path(args.out) / "friction.png"
    plot(curves, outfit.dt, path, f"reference solver on {clip}: drift with and without friction")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
