"""`cha bench physics`: the cloth solver sweep, measured in one run on this machine.

A garment on the anny body driven by a motion clip. At the first resolution every setting runs:
our solver at several tolerances / iteration caps / precisions / Hessians (exact-if-definite vs
always projected), newton Style3D and VBD at several substeps × iterations; at the other
resolutions (garments resampled up to 16k vertices) our default and newton Style3D 1×5, 2×10
and VBD 1×200, scored against our solver at a tight tolerance on the same mesh. Above
--own-max-vertices (default 4500: our solver covers 1k–4k vertices in the bench's ~30 min on
the shared machine) our solver is left out and newton settings are scored against newton
VBD 10×10 instead (labelled in the table). Scores: ε_g, vertex distance, ε_c
GAPS, penetration, ε_e, ms/frame; the table is printed and out/bench/physics.png plots ε_g
against ms/frame (the Pareto front).

    cha bench physics [--quick] [--frames N] [--resolutions 1000,2000,4000,8000,16000] [--own-max-vertices 4500]
                      [--garment tshirt] [--clip deepmimic_walk] [--no-newton] [--out out/bench]
"""
from __future__ import annotations

import argparse
import importlib.util
import math
import sys
from dataclasses import replace
from pathlib import Path

import torch

from cha_bench.common import Column, format_table, saved_figure
from cha_core.physics import SolverConfig
from cha_bench.physics.newton_reference import NewtonConfig
from cha_bench.physics.sweep import SweepRow, describe, garment_scene, run_sweep

TIGHT_REFERENCE = SolverConfig(tolerance=3e-2, max_iterations=200)
OUR_SETTINGS = [SolverConfig(tolerance=3e-1, max_iterations=30), SolverConfig(tolerance=1e-1, max_iterations=10),
                SolverConfig(tolerance=3e-1, max_iterations=30, dtype=torch.float32),
                SolverConfig(tolerance=3e-1, max_iterations=30, hessian="projected")]
NEWTON_SETTINGS = [NewtonConfig(solver="style3d", substeps=1, iterations=5),
                   NewtonConfig(solver="style3d", substeps=1, iterations=30, linear_iterations=50),
                   NewtonConfig(solver="style3d", substeps=2, iterations=10),
                   NewtonConfig(solver="vbd", substeps=1, iterations=200),
                   NewtonConfig(solver="vbd", substeps=10, iterations=10)]
OUR_RESOLUTION_SETTINGS = [SolverConfig(tolerance=3e-1, max_iterations=30)]
NEWTON_REFERENCE = NewtonConfig(solver="vbd", substeps=10, iterations=10)
"""Reference above --own-max-vertices, where our solver is left out."""
NEWTON_RESOLUTION_SETTINGS = [NewtonConfig(solver="style3d", substeps=1, iterations=5),
                              NewtonConfig(solver="style3d", substeps=2, iterations=10),
                              NewtonConfig(solver="vbd", substeps=1, iterations=200)]
SWEEP_COLUMNS = [
    Column("solver", "solver", width=15, align="<"), Column("setting", "setting", width=44, align="<"),
    Column("verts", "vertices", "d", 6), Column("eps_g mm", "chamfer_mm", ".2f", 9),
    Column("mean mm", "mean_distance_mm", ".2f", 8), Column("max mm", "max_distance_mm", ".1f", 8),
    Column("eps_c %", "collision_rate", ".2f", 8), Column("pen mm", "penetration_mm", ".2f", 7),
    Column("eps_e J", "energy_j", ".4f", 9), Column("ms/frame", "ms_per_frame", ".0f", 9),
    Column("conv", lambda row: None if math.isnan(row.converged_fraction) else row.converged_fraction, ".0%", 5)]


def newton_available() -> bool:
    return importlib.util.find_spec("newton") is not None


def plot(rows: list[SweepRow], path: Path, title: str) -> None:
    with saved_figure(path, dpi=130, figsize=(8, 5.5)) as (figure, axis):
        from matplotlib import colormaps

        markers = {"ours": "o", "newton-style3d": "s", "newton-vbd": "^"}
        resolutions = sorted({row.vertices for row in rows})
        colours = colormaps["viridis"]([i / max(len(resolutions) - 1, 1) for i in range(len(resolutions))])
        for row in rows:
            if row.setting.startswith("reference"):
                continue
            colour = colours[resolutions.index(row.vertices)]
            axis.scatter(row.ms_per_frame, max(row.chamfer_mm, 1e-3), marker=markers.get(row.solver, "x"),
                         color=colour, s=50)
            axis.annotate(f"{row.solver.replace('newton-', '')} {row.setting}", (row.ms_per_frame, row.chamfer_mm),
                          fontsize=6, xytext=(3, 3), textcoords="offset points")
        for solver, marker in markers.items():
            axis.scatter([], [], marker=marker, color="grey", label=solver)
        for resolution, colour in zip(resolutions, colours):
            axis.scatter([], [], marker="o", color=colour, label=f"{resolution} vertices")
        axis.set_xscale("log")
        axis.set_yscale("log")
        axis.set_xlabel("ms / frame (this machine, CPU)")
        axis.set_ylabel("ε_g vs tight reference (mm, mean over frames)")
        axis.set_title(title, fontsize=9)
        axis.grid(True, which="both", alpha=0.3)
        axis.legend(fontsize=7)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench physics", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 clip frames, 1000 vertices, fewer settings (~3 min)")
    parser.add_argument("--frames", type=int, default=None, help="clip frames simulated (default 1, quick 1)")
    parser.add_argument("--resolutions", default=None,
                        help="garment vertex budgets, comma separated (default 1000,2000,4000,8000,16000; quick 1000)")
    parser.add_argument("--lead-in", type=int, default=2,
                        help="frames in which the body moves from the canonical pose to the clip's first pose")
    parser.add_argument("--garment", default="tshirt")
    parser.add_argument("--clip", default="deepmimic_walk")
    parser.add_argument("--no-newton", action="store_true", help="our solver only")
    parser.add_argument("--reference-iterations", type=int, default=TIGHT_REFERENCE.max_iterations,
                        help="Newton iterations per contact round of the reference (it stops short of its "
                             "tolerance on fast lead-in steps with 60)")
    parser.add_argument("--own-max-vertices", type=int, default=4500,
                        help="above this our solver is left out and newton VBD 10x10 is the reference (one "
                             "factorisation takes ~0.5 s at 4k vertices, ~3 s at 16k on one core; a 4k frame "
                             "of the reference takes minutes on the shared machine)")
    parser.add_argument("--out", default="out/bench", help="output folder for physics.png")
    args = parser.parse_args(argv)
    frames = args.frames or 1
    reference = replace(TIGHT_REFERENCE, max_iterations=args.reference_iterations)
    resolutions = [int(value) for value in (args.resolutions or ("1000" if args.quick else "1000,2000,4000,8000,16000")).split(",")]
    use_newton = not args.no_newton and newton_available()
    if not args.no_newton and not use_newton:
        print("newton is not installed: sweeping our solver only", file=sys.stderr)
    ours = OUR_SETTINGS[:1] if args.quick else OUR_SETTINGS
    newton = (NEWTON_SETTINGS[2:4] if args.quick else NEWTON_SETTINGS) if use_newton else []
    rows: list[SweepRow] = []
    for index, resolution in enumerate(resolutions):
        scene = garment_scene(args.garment, args.clip, frames, vertex_budget=resolution, lead_in=args.lead_in)
        print(f"scene {scene.name}: {scene.vertex_count} vertices, {scene.frame_count} frames of {args.clip}",
              file=sys.stderr)
        if scene.vertex_count > args.own_max_vertices:
            if use_newton:
                rows.extend(run_sweep(scene, [], NEWTON_RESOLUTION_SETTINGS, reference=NEWTON_REFERENCE, progress=True))
            continue
        settings = (ours, newton) if index == 0 else (OUR_RESOLUTION_SETTINGS,
                                                     NEWTON_RESOLUTION_SETTINGS if use_newton else [])
        rows.extend(run_sweep(scene, *settings, reference=reference, progress=True))
    table = format_table(SWEEP_COLUMNS, rows)
    print(f"cloth solver sweep: {args.garment} on anny, {args.clip}, {frames} frames at 30 fps; reference = "
          f"ours newton tol={reference.tolerance:g} it<={reference.max_iterations} on the same mesh "
          f"(above {args.own_max_vertices} vertices: newton {describe(NEWTON_REFERENCE)} VBD); "
          f"{args.lead_in} lead-in frames from the canonical pose; eps_c = GAPS (% inside); "
          "conv = share of our steps that met their tolerance")
    print(table)
    print("per-frame eps_g (mm) against the reference:")
    for row in rows[1:]:
        if not row.setting.startswith("reference"):
            frames_text = " ".join(f"{value:.1f}" for value in row.per_frame_chamfer_mm)
            print(f"  {row.solver:<15} {row.setting:<44} {row.vertices:>6}: {frames_text}")
    path = Path(args.out) / "physics.png"
    plot(rows, path, f"{args.garment} / {args.clip}, {frames} frames: ε_g vs cost")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
