"""`cha bench render`: milliseconds per frame of the renderer per channel set and resolution.

Scene: the anny body in its rest pose (13,718 vertices, 27,420 triangles, skin, back faces
culled) plus a two-sided upper-garment shell (its torso triangles pushed 1 cm out along the
normals), a new seeded Appearance every frame, pinhole orbit camera at 2.5 m. Prints a
table of median wall-clock and CPU ms per frame and writes a bar plot.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from cha_bench.common import Column, format_table, saved_figure
from cha_core.render.appearance import AppearanceSampler
from cha_core.render.camera import orbit_camera
from cha_core.render.renderer import CHANNELS, Renderer
from cha_core.render.scene import CLASS_IDS, Mesh, vertex_normals

CHANNEL_SETS: dict[str, tuple[str, ...]] = {
    "normal": ("normal",),
    "rgb": ("rgb",),
    "rgb+labels": ("rgb", "labels"),
    "normal+depth+labels": ("normal", "depth", "labels"),
    "all": CHANNELS,
}
RESOLUTIONS = (256, 512, 1024)
TARGET_MS_512 = 50.0


def anny_scene() -> list[Mesh]:
    """Body (skin) and torso shell (upper garment) in the world frame, y up, facing +z."""
    from cha_core.body.anny_backend import anny_cache_dir

    anny_cache_dir()
    import anny  # heavy import (torch model), only needed here

    model = anny.Anny()
    output = model()
    anny_vertices = output["vertices"][0].detach().cpu().numpy().astype(np.float64)
    faces = model.get_triangular_faces().cpu().numpy().astype(np.int64)
    # anny is z up and faces -y; world here is y up and faces +z.
    vertices = np.stack([anny_vertices[:, 0], anny_vertices[:, 2], -anny_vertices[:, 1]], axis=1)
    vertices[:, 1] -= vertices[:, 1].min()
    height = vertices[:, 1].max()
    normals = vertex_normals(vertices, faces)
    in_torso = (vertices[:, 1] > 0.48 * height) & (vertices[:, 1] < 0.82 * height)
    torso_faces = faces[np.all(in_torso[faces], axis=1)]
    used = np.unique(torso_faces)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    shell_vertices = vertices[used] + 0.01 * normals[used]
    return [
        Mesh(vertices.astype(np.float32), faces, labels=CLASS_IDS["skin"], two_sided=False),
        Mesh(shell_vertices.astype(np.float32), remap[torso_faces], labels=CLASS_IDS["upper_garment"]),
    ]


def time_renders(renderer: Renderer, meshes: list[Mesh], resolution: int, channels: tuple[str, ...],
                 frames: int, seed: int = 0) -> tuple[float, float]:
    """Median (wall-clock ms, process CPU ms) of one render() call after two warm-up frames.

    CPU time counts all threads of this process (llvmpipe rasterises on worker threads); on a
    loaded machine wall time exceeds it.
    """
    centre = np.array([0.0, 0.9, 0.0])
    sampler = AppearanceSampler(seed)
    wall, cpu = [], []
    for frame in range(frames + 2):
        camera = orbit_camera(centre, 2.0 * np.pi * frame / max(frames, 1), 2.5, resolution, resolution)
        appearance = sampler.sample()
        wall_start, cpu_start = time.perf_counter(), time.process_time()
        renderer.render(meshes, camera, appearance, channels=channels)
        wall.append(time.perf_counter() - wall_start)
        cpu.append(time.process_time() - cpu_start)
    return float(np.median(wall[2:]) * 1000.0), float(np.median(cpu[2:]) * 1000.0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench render", description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="timed frames per cell (1024²: half)")
    parser.add_argument("--out", type=Path, default=Path("out/bench/render.png"), help="plot path")
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error("--frames must be >= 1")

    from tqdm import tqdm

    meshes = anny_scene()
    triangles = sum(len(mesh.faces) for mesh in meshes)
    results: dict[str, dict[int, tuple[float, float]]] = {name: {} for name in CHANNEL_SETS}
    with Renderer() as renderer:
        info = renderer.ctx.info
        cells = [(name, resolution) for name in CHANNEL_SETS for resolution in RESOLUTIONS]
        for name, resolution in tqdm(cells, desc="render bench"):
            frames = args.frames if resolution <= 512 else max(1, args.frames // 2)
            results[name][resolution] = time_renders(renderer, meshes, resolution, CHANNEL_SETS[name], frames)

    load = os.getloadavg()[0]
    print(f"\nrenderer: {info['GL_RENDERER']} ({info['GL_VERSION']}), {os.cpu_count()} CPUs, "
          f"load average {load:.1f}, scene {triangles} triangles")
    print("median ms per frame, wall / CPU")
    print(format_table([Column("channels", 0, width=22, align="<")]
                       + [Column(f"{r}²", lambda item, r=r: f"{item[1][r][0]:.1f} / {item[1][r][1]:.1f}", width=15)
                          for r in RESOLUTIONS], results.items()))
    all_wall, all_cpu = results["all"][512]
    verdict = "meets" if all_wall <= TARGET_MS_512 else "misses"
    print(f"\nall channels at 512²: {all_wall:.1f} ms wall, {all_cpu:.1f} ms CPU "
          f"(wall {verdict} the {TARGET_MS_512:.0f} ms target)")

    with saved_figure(args.out, dpi=120, figsize=(8, 4.5)) as (_, axis):
        width = 0.8 / len(CHANNEL_SETS)
        positions = np.arange(len(RESOLUTIONS))
        for index, (name, row) in enumerate(results.items()):
            offsets = positions + (index - (len(CHANNEL_SETS) - 1) / 2) * width
            axis.bar(offsets, [row[r][0] for r in RESOLUTIONS], width, label=f"{name} (wall)")
            axis.scatter(offsets, [row[r][1] for r in RESOLUTIONS], color="black", marker="_", s=80, zorder=3)
        axis.scatter([], [], color="black", marker="_", s=80, label="CPU time")
        axis.axhline(TARGET_MS_512, color="black", linestyle="--", linewidth=1, label="50 ms target (512²)")
        axis.set_xticks(positions, [f"{r}²" for r in RESOLUTIONS])
        axis.set_ylabel("ms per frame (median)")
        axis.set_title(f"CHA renderer, {info['GL_RENDERER'].split(' (')[0]}, {triangles} triangles, "
                       f"load {load:.1f}")
        axis.legend(fontsize=8)
    print(f"plot: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
