"""`cha bench cloth --part recovery`: static recovery and C = L × K edge collapse.

1. Synthetic recovery. Data-engine garments on the mean anny body (make_garment, reduced by the
   L × K edge collapse to about --vertices vertices) are the rest templates. Each gets dynamic
   wrinkles (bunch_wrinkles: the garment pushed up into sinusoidal folds along the body axis,
   arc length kept, so the folds are excess material as in real bunching; vertices may start
   inside the body). Both the template and the wrinkled garment are recovered (RecoveryConfig
   defaults; skirts and dresses with their top rim pinned as a waistband, since the lofted
   data-engine skirt keeps its ease at the waist and would slide down). Columns: wrinkle
   energy = flat-rest bending energy (mJ, the material's stiffness) of the template's static
   state / the wrinkled input / the recovered garment; "excess removed"
   = share of the wrinkled input's energy above the template's static state that recovery
   removed; distances (mean per vertex, mm): wrinkled→template, recovered→template, and
   recovered→recovered template (the template itself sags under gravity: its own static state
   is the fair reference); min signed distance to the body after recovery (mm); Newton
   iterations; ms. Knob rows on the first garment (max_iterations, max_step, membrane_scale,
   smoothness_weight) show accuracy against time.
2. Real dress (Vlasic samba, ../shared/data/vlasic_samba): the dress is cropped from the
   watertight scan as the faces between --crop heights (fractions of the subject's height, hem
   to waist) within --radius of the body axis, and the inner body is a stand-in made from a
   slightly taller crop (Laplacian-smoothed, then moved inwards along its normals by
   --inner-offset m), since the scan has no body under the dress; the crop's top rim (its top
   1 cm) is pinned, as nothing else holds the cut-out dress up. Wrinkle energy before/after,
   min signed distance to the stand-in, iterations, ms per frame.
3. Edge collapse vs quadric decimation (pymeshlab's quadric edge collapse, optimal placement,
   boundary and topology preserved) on the samba scan (closed, 19,938 faces) and on a T-shirt
   template (open), L x K at two curvature floors, with and without projection back onto the
   input surface: symmetric Hausdorff and mean surface distance (mm, --samples points sampled
   on each surface against the other, libigl exact point-mesh distance), triangle quality (edge
   length CV = std / mean, smallest angle in degrees), wall and process CPU ms (CPU time is the
   steadier number on a shared machine) per vertex budget.
   Writes out/bench/cloth_recovery.png.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import igl
import numpy as np
import pymeshlab
import torch
import trimesh

from cha_bench.common import SAMBA_DIR, Column, format_table, missing_data, saved_figure
from cha_core.recovery.edge_collapse import EdgeCollapseConfig, collapse_edges
from cha_core.recovery.rest_state import RecoveryConfig, RecoveryResult, recover_rest_state
from cha_core.garments.geometry import largest_component, smooth_field, triangle_quality, vertex_normals

UP = np.array([0.0, 1.0, 0.0])
HANGING_TYPES = ("skirt", "dress")
"""make_garment's lofted skirts keep their ease at the waist, so nothing on the body holds them up
(unpinned, a recovered skirt slid 28 cm down): their top rim is pinned, as a waistband would be."""


def bunch_wrinkles(vertices: np.ndarray, faces: np.ndarray, amplitude: float = 0.004,
                   wavelength: float = 0.08, up: np.ndarray = UP) -> np.ndarray:
    """Synthetic dynamic wrinkles: folds of `amplitude` m and `wavelength` m along `up`.

    Heights below the garment's top are compressed by s = 1 / (1 + (πA/λ)²) about the top and the
    surface is displaced along its normals by A sin(2π d / λ) (d the compressed depth below the
    top), so the folded arc length matches the original length to second order: the folds are
    excess material, as when a sleeve or a skirt bunches up. Returns (V, 3) positions.
    """
    if not (amplitude >= 0 and wavelength > 0):
        raise ValueError(f"need amplitude >= 0 and wavelength > 0, got {amplitude}, {wavelength}")
    vertices = np.asarray(vertices, np.float64)
    height = vertices @ up
    top = height.max()
    wave = 2.0 * np.pi / wavelength
    depth = (top - height) / (1.0 + (amplitude * wave) ** 2 / 4.0)
    compressed = vertices + ((top - depth) - height)[:, None] * up
    return compressed + amplitude * np.sin(wave * depth)[:, None] * vertex_normals(compressed, faces)


def surface_distances(vertices_a: np.ndarray, faces_a: np.ndarray, vertices_b: np.ndarray,
                      faces_b: np.ndarray, samples: int = 20000, seed: int = 0) -> tuple[float, float]:
    """(symmetric Hausdorff, mean) surface distance in the vertices' units: `samples` points
    sampled uniformly on each surface, exact distance to the other (libigl)."""
    distances = []
    for index, (source, target) in enumerate((((vertices_a, faces_a), (vertices_b, faces_b)),
                                              ((vertices_b, faces_b), (vertices_a, faces_a)))):
        points = trimesh.sample.sample_surface(trimesh.Trimesh(*source, process=False), samples,
                                               seed=seed + index)[0]
        squared = igl.point_mesh_squared_distance(np.ascontiguousarray(points, np.float64),
                                                  np.ascontiguousarray(target[0], np.float64),
                                                  np.ascontiguousarray(target[1], np.int64))[0]
        distances.append(np.sqrt(np.maximum(squared, 0.0)))
    return float(max(d.max() for d in distances)), float(0.5 * sum(d.mean() for d in distances))


def quadric_decimation(vertices: np.ndarray, faces: np.ndarray, target_vertices: int
                       ) -> tuple[np.ndarray, np.ndarray, float]:
    """pymeshlab quadric edge collapse to about target_vertices vertices: (vertices, faces, ms)."""
    mesh_set = pymeshlab.MeshSet()
    mesh_set.add_mesh(pymeshlab.Mesh(vertices, faces.astype(np.int32)))
    euler = len(vertices) - len(faces) / 2.0  # V − F/2 = V − E + F for a triangle mesh, boundary aside
    started = time.perf_counter()
    mesh_set.meshing_decimation_quadric_edge_collapse(
        targetfacenum=max(4, int(round(2 * (target_vertices - euler)))), preserveboundary=True,
        preservetopology=True, optimalplacement=True)
    ms = 1e3 * (time.perf_counter() - started)
    mesh = mesh_set.current_mesh()
    return np.asarray(mesh.vertex_matrix(), np.float64), np.asarray(mesh.face_matrix(), np.int64), ms


def top_rim(vertices: np.ndarray, depth: float = 0.01) -> np.ndarray:
    """(V,) bool: vertices within `depth` m of the highest one (a waistband or a cut rim to pin)."""
    return vertices[:, 1] >= vertices[:, 1].max() - depth


def mean_distance_mm(a: np.ndarray, b: np.ndarray) -> float:
    return float(1e3 * np.linalg.norm(a - b, axis=1).mean())


def _synthetic_rows(garment_types: list[str], target_vertices: int, config: RecoveryConfig,
                    sweep: list[int]) -> tuple[list[list], list[list]]:
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.garments import make_garment

    avatar = make_body_avatar(None, "bench-cloth")
    body_vertices, body_faces = avatar.body.vertices.astype(np.float64), avatar.body.faces
    rows, sweep_rows = [], []
    for index, garment_type in enumerate(garment_types):
        mesh = make_garment(garment_type, avatar).mesh
        coarse = collapse_edges(mesh.vertices, mesh.faces, EdgeCollapseConfig(target_vertex_count=target_vertices))
        template, faces = coarse.vertices, coarse.faces
        wrinkled = bunch_wrinkles(template, faces)
        waistband = top_rim(template) if garment_type in HANGING_TYPES else None
        rest = recover_rest_state(template, faces, body_vertices, body_faces, config, waistband)
        recovered = recover_rest_state(wrinkled, faces, body_vertices, body_faces, config, waistband)
        rows.append(_synthetic_row(garment_type, len(template), template, wrinkled, rest, recovered))
        if index == 0:
            variants = [(f"its<={iterations}", {"max_iterations": iterations}) for iterations in sweep]
            variants += [("max_step 10 mm", {"max_step": 0.01}), ("membrane x0.1", {"membrane_scale": 0.1}),
                         ("smoothness x0", {"smoothness_weight": 0.0}),
                         ("friction 0", {"friction_stiffness": 0.0}), ("friction 1e4", {"friction_stiffness": 1e4})]
            for label, change in variants:
                run = recover_rest_state(wrinkled, faces, body_vertices, body_faces, replace(config, **change),
                                         waistband)
                sweep_rows.append(_synthetic_row(f"{garment_type} {label}", len(template), template,
                                                 wrinkled, rest, run))
    return rows, sweep_rows


def _synthetic_row(name: str, count: int, template: np.ndarray, wrinkled: np.ndarray, rest: RecoveryResult,
                   recovered: RecoveryResult) -> list:
    excess = recovered.wrinkle_energy_before - rest.wrinkle_energy_after
    removed = 100.0 * (recovered.wrinkle_energy_before - recovered.wrinkle_energy_after) / max(excess, 1e-30)
    return [name, count, 1e3 * rest.wrinkle_energy_after, 1e3 * recovered.wrinkle_energy_before,
            1e3 * recovered.wrinkle_energy_after, removed, mean_distance_mm(wrinkled, template),
            mean_distance_mm(recovered.vertices, template), mean_distance_mm(recovered.vertices, rest.vertices),
            1e3 * recovered.min_signed_distance_after, recovered.iterations, recovered.ms]


def samba_dress(frame: int, crop: tuple[float, float], radius: float, inner_offset: float,
                inner_margin: float = 0.04, smoothing: int = 15
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The cropped dress (vertices, faces) of one samba frame and its stand-in inner body.

    Dress: the largest connected part of the faces whose vertices lie between the crop heights
    (fractions of the subject's height) and within `radius` m of the vertical axis through the
    crop's median (which leaves out the hands). Inner body (the scan has none under the dress):
    the same crop widened by inner_margin of the height at both ends (so the dress's rims lie
    well inside its extent), Laplacian-smoothed (`smoothing` iterations) and moved
    `inner_offset` m inwards along its normals."""
    mesh = trimesh.load(SAMBA_DIR / f"mesh_{frame:04d}.obj", process=False)
    vertices, faces = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)

    def crop_faces(low_fraction: float, high_fraction: float) -> tuple[np.ndarray, np.ndarray]:
        height = vertices[:, 1]
        low = height.min() + low_fraction * np.ptp(height)
        high = height.min() + high_fraction * np.ptp(height)
        in_band = (height >= low) & (height <= high)
        axis = np.median(vertices[in_band][:, [0, 2]], axis=0)
        inside = in_band & (np.linalg.norm(vertices[:, [0, 2]] - axis, axis=1) <= radius)
        return largest_component(vertices, faces[inside[faces].all(axis=1)])

    dress_vertices, dress_faces = crop_faces(*crop)
    inner_vertices, inner_faces = crop_faces(crop[0] - inner_margin, crop[1] + inner_margin)
    smoothed = smooth_field(inner_vertices, inner_faces, iterations=smoothing)
    return dress_vertices, dress_faces, smoothed - inner_offset * vertex_normals(smoothed, inner_faces), inner_faces


def _samba_rows(frames: list[int], crop: tuple[float, float], radius: float, inner_offset: float,
                config: RecoveryConfig) -> list[list]:
    rows = []
    for frame in frames:
        dress, dress_faces, inner, inner_faces = samba_dress(frame, crop, radius, inner_offset)
        result = recover_rest_state(dress, dress_faces, inner, inner_faces, config, pinned=top_rim(dress))
        rows.append([frame, len(result.vertices), 1e3 * result.wrinkle_energy_before,
                     1e3 * result.wrinkle_energy_after,
                     100.0 * (1.0 - result.wrinkle_energy_after / max(result.wrinkle_energy_before, 1e-30)),
                     1e3 * result.min_signed_distance_before, 1e3 * result.min_signed_distance_after,
                     result.iterations, result.ms])
    return rows


def _decimation_rows(name: str, vertices: np.ndarray, faces: np.ndarray, budgets: list[int], samples: int
                     ) -> list[list]:
    rows = []
    variants = (("L x K floor 1/m", 1.0, False), ("L x K floor 10/m", 10.0, False),
                ("L x K floor 10/m + projection", 10.0, True))
    for budget in budgets:
        for label, floor, project in variants:
            cpu = time.process_time()
            config = EdgeCollapseConfig(target_vertex_count=budget, curvature_floor=floor,
                                        project_to_surface=project)
            result = collapse_edges(vertices, faces, config)
            cpu_ms = 1e3 * (time.process_time() - cpu)
            hausdorff, mean = surface_distances(vertices, faces, result.vertices, result.faces, samples)
            quality = triangle_quality(result.vertices, result.faces)
            rows.append([name, budget, label, len(result.vertices), 1e3 * hausdorff, 1e3 * mean,
                         quality["edge_cv"], quality["min_angle_deg"], result.ms, cpu_ms])
        cpu = time.process_time()
        quadric_vertices, quadric_faces, ms = quadric_decimation(vertices, faces, budget)
        cpu_ms = 1e3 * (time.process_time() - cpu)
        hausdorff, mean = surface_distances(vertices, faces, quadric_vertices, quadric_faces, samples)
        quality = triangle_quality(quadric_vertices, quadric_faces)
        rows.append([name, budget, "quadric (pymeshlab)", len(quadric_vertices), 1e3 * hausdorff, 1e3 * mean,
                     quality["edge_cv"], quality["min_angle_deg"], ms, cpu_ms])
    return rows


def _columns(*specs: tuple[str, str]) -> list[Column]:
    """Columns of list rows, one (header, number format) each, in row order."""
    return [Column(header, index, number) for index, (header, number) in enumerate(specs)]


SYNTHETIC_COLUMNS = _columns(("garment", ""), ("V", "d"), ("E rest", ".2f"), ("E wrinkled", ".2f"),
                             ("E recovered", ".2f"), ("excess removed %", ".2f"), ("wrinkled-tmpl", ".2f"),
                             ("recovered-tmpl", ".2f"), ("recovered-rest", ".2f"), ("min sd mm", ".2f"),
                             ("its", "d"), ("ms", ".2f"))
SAMBA_COLUMNS = _columns(("frame", "d"), ("V", "d"), ("E before", ".2f"), ("E after", ".2f"), ("removed %", ".2f"),
                         ("min sd before mm", ".2f"), ("min sd after mm", ".2f"), ("its", "d"), ("ms", ".2f"))
DECIMATION_COLUMNS = _columns(("mesh", ""), ("budget", "d"), ("method", ""), ("V", "d"), ("Hausdorff", ".2f"),
                              ("mean", ".2f"), ("edge CV", ".2f"), ("min angle", ".2f"), ("ms", ".2f"),
                              ("cpu ms", ".2f"))


def _print_table(title: str, columns: list[Column], rows: list[list]) -> None:
    print("\n" + format_table(columns, rows, title, rule=False, separator="  "))


def _plot(decimation_rows: list[list], path: Path) -> None:
    meshes = list(dict.fromkeys(row[0] for row in decimation_rows))
    with saved_figure(path, 2, len(meshes), dpi=100, figsize=(5 * len(meshes), 8), squeeze=False) as (figure, axes):
        for column, mesh in enumerate(meshes):
            for label in dict.fromkeys(row[2] for row in decimation_rows):
                rows = [row for row in decimation_rows if row[0] == mesh and row[2] == label]
                counts = [row[3] for row in rows]
                axes[0, column].plot(counts, [row[4] for row in rows], "o-", label=label)
                axes[1, column].plot(counts, [row[9] for row in rows], "o-", label=label)
            axes[0, column].set(title=f"{mesh}: Hausdorff error", xlabel="vertices", ylabel="mm", xscale="log")
            axes[1, column].set(title=f"{mesh}: CPU time", xlabel="vertices", ylabel="ms", xscale="log", yscale="log")
            axes[0, column].legend()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench cloth --part recovery", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--garments", nargs="+", default=["tshirt", "skirt"], help="make_garment types")
    parser.add_argument("--vertices", type=int, default=1500, help="template vertex count (edge collapse)")
    parser.add_argument("--sweep", type=int, nargs="*", default=[3, 10, 20],
                        help="max_iterations sweep (first garment)")
    parser.add_argument("--frames", type=int, nargs="*", default=[0, 85], help="samba frames (multiples of 5)")
    parser.add_argument("--crop", type=float, nargs=2, default=[0.35, 0.56],
                        help="dress crop: height fractions of the subject (near the hem, near the waist)")
    parser.add_argument("--radius", type=float, default=0.2, help="m, dress crop radius around the body axis")
    parser.add_argument("--inner-offset", type=float, default=0.02, help="m, stand-in body inside the dress")
    parser.add_argument("--budgets", type=int, nargs="+", default=[4000, 2000, 1000, 500],
                        help="vertex budgets of the decimation comparison")
    parser.add_argument("--samples", type=int, default=20000, help="surface samples per distance direction")
    parser.add_argument("--out", type=Path, default=Path("out/bench/cloth_recovery.png"))
    parser.add_argument("--skip", nargs="*", default=[], choices=["synthetic", "samba", "decimation"])
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    config = RecoveryConfig()

    if "synthetic" not in args.skip:
        rows, sweep_rows = _synthetic_rows(args.garments, args.vertices, config, args.sweep)
        _print_table("Static recovery of synthetic wrinkles (mean anny body, cotton; energies mJ, distances mm)",
                     SYNTHETIC_COLUMNS, rows + sweep_rows)
    if "samba" not in args.skip:
        if SAMBA_DIR.is_dir():
            rows = _samba_rows(args.frames, tuple(args.crop), args.radius, args.inner_offset, config)
            _print_table(f"Static recovery of the Vlasic samba dress (crop {args.crop[0]:.2f}-{args.crop[1]:.2f} "
                         f"of the height; stand-in body {args.inner_offset * 1e3:.0f} mm inside; energies mJ)",
                         SAMBA_COLUMNS, rows)
        else:
            print("\n" + missing_data(SAMBA_DIR, "real-dress recovery (Vlasic samba)"))
    if "decimation" not in args.skip:
        decimation_rows = []
        if SAMBA_DIR.is_dir():
            scan = trimesh.load(SAMBA_DIR / "mesh_0000.obj", process=False)
            decimation_rows += _decimation_rows("samba scan", np.asarray(scan.vertices, np.float64),
                                                np.asarray(scan.faces, np.int64), args.budgets, args.samples)
        else:
            print("\n" + missing_data(SAMBA_DIR, "edge collapse on the samba scan"))
        from cha_core.avatar.body_avatar import make_body_avatar
        from cha_core.garments import make_garment

        shirt = make_garment("tshirt", make_body_avatar(None, "bench-cloth")).mesh
        decimation_rows += _decimation_rows("tshirt", shirt.vertices.astype(np.float64), shirt.faces,
                                            [b for b in args.budgets if b < len(shirt.vertices)], args.samples)
        _print_table("Edge collapse (C = L x K) vs quadric decimation (distances mm to the input surface)",
                     DECIMATION_COLUMNS, decimation_rows)
        _plot(decimation_rows, args.out)
        print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
