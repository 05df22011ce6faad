"""`cha bench effects`: time saved and error cost of every planner decision.

For each effect, a scene where it is absent (the planner drops it: time saved and ε_g against
the full simulation, which should be ~0) and a scene where it matters (the planner keeps it:
what forcing it off would cost). "Full" is the same scene and stepper with that one effect
forced on (the planner's run itself where the planner keeps it). Scenes: the mean anny body,
coarse garments (make_garment remeshed to --edge m, ~200 vertices, so the default run takes
about a minute on 2 cores), --frames frames at 30 fps of deepmimic_walk (the still scenes hold
its first pose). Every scene starts from its garments
settled on its first pose (6 implicit steps of 0.25 s, at most 30 iterations each) moving
with the skinned velocity; ClothSolver at tolerance 0.1 m/s², float64. Prints a table and
writes out/bench/effects.png.

Separation matters on `tshirt_over_undershirt`: a T-shirt (3 cm ease) over a tight undershirt
(5 mm ease); settled, the T-shirt rests on the undershirt at the shoulders, so without
the separation term it sinks through it onto the body.

Times: ms per frame = CPU time (time.process_time, all threads of this process) of the
stepper's step (plan + garment updates), so that other processes' load on a shared machine does
not enter the saving.

Error columns: ε_g mm = mean over frames of the Chamfer distance (cha_core.metrics) to the
full simulation, over all garments; in-view ε_g counts only garments the viewer sees;
layer % = outer-garment vertices closer to the body than the inner garment under them (last frame);
kept = outer vertices the joint solver kept outside the inner garment, mean per frame of the full
run (0: the separation term never engaged).
"""
from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cha_bench.common import Column, format_table, saved_figure
from cha_core.avatar.model import Avatar, GarmentData, MeshData
from cha_core.config import config_from_yaml
from cha_core.effects.analysis import analyze_garments
from cha_core.effects.cheap import project_out_of_body
from cha_core.effects.config import EffectsConfig
from cha_core.effects.stepper import FrameResult, PlannedStepper
from cha_core.garments.geometry import SurfaceQuery, compact, isotropic_remesh, vertex_normals

DT = 1.0 / 30.0
CLIP = "deepmimic_walk"


@dataclass
class Scene:
    """One benchmark scene: garments, body frames, skinned garments per frame and a camera."""

    name: str
    garments: list[GarmentData]
    body_frames: list[np.ndarray]
    skinned_frames: list[dict[str, np.ndarray]]
    body_faces: np.ndarray
    motion: str
    camera: object = None
    start: dict[str, np.ndarray] | None = None
    force: dict[str, bool] | None = None  # effects this scene forces for every run (e.g. inertia on)


@dataclass
class Run:
    """The frames of one run and the CPU time of its steps (s)."""

    frames: list[FrameResult]
    cpu_s: float

    @property
    def ms(self) -> float:
        return 1e3 * self.cpu_s

    def kept_per_frame(self) -> float:
        """Outer vertices kept by the separation term, summed over pairs, mean per frame."""
        return float(np.mean([sum(frame.kept_vertices.values()) for frame in self.frames]))

    def modes(self) -> str:
        seen = []
        for frame in self.frames:
            for plan in frame.plan.garments.values():
                label = f"{plan.name}:{plan.mode}" + ("+sep" if plan.separation_from else "")
                if label not in seen:
                    seen.append(label)
        return " ".join(seen)


def coarse_garment(garment: GarmentData, body, edge_m: float, keep_below_m: float | None = None) -> GarmentData:
    """The garment remeshed to edge_m (optionally cut to faces below height keep_below_m),
    kept 4 mm outside the canonical body, skin weights transferred again."""
    vertices, faces = isotropic_remesh(garment.mesh.vertices, garment.mesh.faces, edge_m)
    if keep_below_m is not None:
        vertices, faces = compact(vertices, faces[vertices[faces].mean(axis=1)[:, 1] < keep_below_m])
    vertices, _ = project_out_of_body(vertices, body.vertices, body.faces, 4e-3, body.query)
    return with_vertices(garment, body, vertices, faces)


def with_vertices(garment: GarmentData, body, vertices: np.ndarray, faces: np.ndarray) -> GarmentData:
    """The garment with new rest vertices (V, 3) and faces, skin weights transferred from the body."""
    from cha_core.garments import transfer_skin_weights

    bones, weights = transfer_skin_weights(body, vertices, faces)
    mesh = MeshData(vertices=vertices.astype(np.float32), faces=faces,
                    normals=vertex_normals(vertices, faces).astype(np.float32), skin_bones=bones,
                    skin_weights=weights)
    return GarmentData(**{**garment.__dict__, "mesh": mesh})


def build_scenes(frames: int, edge_m: float) -> tuple[dict[str, Scene], object]:
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.motion.library import load_clip
    from cha_core.drive.poser import AvatarPoser
    from cha_core.garments import GarmentBody, GarmentSize, make_garment
    from cha_core.render import orbit_camera

    avatar = make_body_avatar(None, "effects-bench")
    body = GarmentBody.from_avatar(avatar)
    leggings = make_garment("pants", body, GarmentSize(ease_m=0.005), name="leggings")
    tshirt = make_garment("tshirt", body, GarmentSize(ease_m=0.03), inner=[leggings])
    cropped = make_garment("tanktop", body, GarmentSize(ease_m=0.03, length=0.3), name="crop_top")
    tight_top = make_garment("tshirt", body, GarmentSize(ease_m=0.005), name="tight_top")
    undershirt = GarmentData(**{**make_garment("tshirt", body, GarmentSize(ease_m=0.005), name="undershirt").__dict__,
                                "layer": 0})
    over_undershirt = make_garment("tshirt", body, GarmentSize(ease_m=0.03), inner=[undershirt], name="outer_tshirt")
    coarse = {"leggings": coarse_garment(leggings, body, edge_m), "tshirt": coarse_garment(tshirt, body, edge_m),
              "crop_top": coarse_garment(cropped, body, edge_m), "tight_top": coarse_garment(tight_top, body, edge_m),
              "undershirt": coarse_garment(undershirt, body, edge_m),
              "outer_tshirt": coarse_garment(over_undershirt, body, edge_m),
              "low_leggings": coarse_garment(GarmentData(**{**leggings.__dict__, "name": "low_leggings"}),
                                             body, edge_m, keep_below_m=-0.03)}
    garments = coarse
    posed = Avatar(avatar.avatar_id, avatar.skeleton, avatar.body, list(garments.values()),
                   canonical_pose=avatar.canonical_pose)
    poser = AvatarPoser(posed)
    names = list(garments)

    def pose_all(params_list):
        bodies, skinned = [], []
        for params in params_list:
            body_vertices, parts = poser.pose(params)
            bodies.append(body_vertices.astype(np.float64))
            skinned.append({name: part.astype(np.float64) for name, part in zip(names, parts)})
        return bodies, skinned

    walk = load_clip(CLIP)
    moving = pose_all([walk.params(i) for i in range(frames + 2)])
    still = pose_all([walk.params(0)] * (frames + 2))
    torso = orbit_camera(moving[0][0].mean(axis=0) + np.array([0.0, 0.25, 0.0]), yaw=0.0, distance=1.2)
    legs = orbit_camera(moving[0][0].mean(axis=0) + np.array([0.0, -0.75, 0.0]), yaw=0.0, distance=1.0)

    def scene(name, chosen, motion, camera=None, force=None):
        bodies, skinned = {"walk": moving, "still": still}[motion]
        return Scene(name, [garments[g] for g in chosen], bodies, [{g: s[g] for g in chosen} for s in skinned],
                     body.faces, motion, camera, force=force)

    scenes = {
        "two_layers_apart": scene("two_layers_apart", ["crop_top", "low_leggings"], "walk"),
        "tshirt_over_undershirt": scene("tshirt_over_undershirt", ["outer_tshirt", "undershirt"], "walk"),
        "tight_top": scene("tight_top", ["tight_top"], "walk"),
        # inertia forced on, so that the still body's static update does not preempt the rule
        "tight_top_still": scene("tight_top_still", ["tight_top"], "still", force={"inertia": True}),
        "loose_tshirt": scene("loose_tshirt", ["tshirt"], "walk", torso),
        "tshirt_legs_view": scene("tshirt_legs_view", ["tshirt"], "walk", legs),
        "still_body": scene("still_body", ["tshirt"], "still"),
    }
    return scenes, body


def settle(scene: Scene, solver_config, steps: int = 6, dt: float = 0.25) -> dict[str, np.ndarray]:
    """Garments of a scene brought towards rest on its first simulated body pose by large implicit
    steps (inner layers first, each against the body and the settled layers under it), each
    step capped at 30 Newton iterations and one contact round to bound the cost."""
    from dataclasses import replace

    from cha_core.physics import ClothSolver, ClothState, ClothTopology
    from cha_core.physics.scenes import merge_meshes

    settled: dict[str, np.ndarray] = {}
    body = (scene.body_frames[1], scene.body_faces)
    faces = {garment.name: garment.mesh.faces for garment in scene.garments}
    for garment in sorted(scene.garments, key=lambda g: g.layer):
        collider = merge_meshes(body, *[(x, faces[name]) for name, x in settled.items()])
        solver = ClothSolver(ClothTopology.from_mesh(garment.mesh.vertices, garment.mesh.faces),
                             garment.material(),
                             replace(solver_config, tolerance=0.5, max_iterations=30, contact_rounds=1))
        state = ClothState.at_rest(scene.skinned_frames[1][garment.name])
        for _ in range(steps):
            state, _ = solver.step(state, *collider, dt)
        settled[garment.name] = state.x_current.double().numpy()
    return settled


def run_scene(scene: Scene, config: EffectsConfig, solver_config, canonical,
              compare: dict[str, EffectsConfig] | None = None) -> tuple[Run, dict[str, int]]:
    """Run a scene under config (from its second frame, with the skinned velocity of the first);
    for each config in `compare`, count the frames whose plan under it equals the run's plan."""
    analysis = analyze_garments(canonical.vertices, canonical.faces, scene.garments, config)
    stepper = PlannedStepper(scene.garments, scene.body_faces, analysis, config, solver_config, DT)
    skinned = scene.skinned_frames
    start = skinned[1] if scene.start is None else scene.start
    # the settled garments start with the skinned velocity of the first frame
    previous = {name: start[name] - (skinned[1][name] - skinned[0][name]) for name in start}
    stepper.reset(scene.body_frames[1], start, skinned[1], previous, scene.body_frames[0])
    frames, agreeing, cpu_s = [], dict.fromkeys(compare or {}, 0), 0.0
    for body_next, skinned_next in zip(scene.body_frames[2:], skinned[2:]):
        own = stepper.plan(body_next, skinned_next, scene.camera).signature()
        for key, other in (compare or {}).items():
            agreeing[key] += stepper.plan(body_next, skinned_next, scene.camera, other).signature() == own
        started = time.process_time()
        frames.append(stepper.step(body_next, skinned_next, scene.camera))
        cpu_s += time.process_time() - started
    return Run(frames, cpu_s), agreeing


def geometric_error_mm(run: Run, reference: Run, camera=None, margin_px: float = 32.0) -> float:
    """Mean ε_g (mm) of run against reference over frames and garments; with a camera only the
    garments the viewer sees in the reference (0 when it sees none)."""
    from cha_core.effects.analysis import view_fraction
    from cha_core.metrics import chamfer_distance

    errors = []
    for frame, truth in zip(run.frames, reference.frames):
        for name, reference_positions in truth.positions.items():
            if camera is not None and view_fraction(camera, reference_positions, margin_px) == 0.0:
                continue
            errors.append(chamfer_distance(frame.positions[name], reference_positions))
    return 1e3 * float(np.mean(errors)) if errors else 0.0


def layer_violation_percent(run: Run, scene: Scene, analysis) -> float:
    """Outer-garment vertices closer to the body than the inner-garment point nearest to them,
    at the last frame, % of the outer vertices within 3 cm of the inner garment (worst pair)."""
    last = run.frames[-1].positions
    faces = {garment.name: garment.mesh.faces for garment in scene.garments}
    body = SurfaceQuery(scene.body_frames[-1], scene.body_faces)
    worst = 0.0
    for overlap in analysis.overlaps:
        distance, point, _, _ = SurfaceQuery(last[overlap.inner], faces[overlap.inner]).nearest(last[overlap.outer])
        near = np.abs(distance) < 0.03
        if near.any():
            inside = body.signed_distance(last[overlap.outer][near]) < body.signed_distance(point[near])
            worst = max(worst, 100.0 * float(inside.mean()))
    return worst


def body_collision_percent(run: Run, scene: Scene) -> float:
    """ε_c (GAPS) of the last frame, worst garment, %."""
    from cha_core.metrics import collision_rate_gaps

    return max(collision_rate_gaps(x, scene.body_frames[-1], scene.body_faces)
               for x in run.frames[-1].positions.values())


CASES = (
    ("separation", "two_layers_apart", "absent"), ("separation", "tshirt_over_undershirt", "matters"),
    ("cloth_dynamics", "tight_top_still", "absent"), ("cloth_dynamics", "tight_top", "matters"),
    ("cloth_dynamics", "loose_tshirt", "matters"),
    ("inertia", "still_body", "absent"), ("inertia", "loose_tshirt", "matters"),
    ("offscreen_simulation", "tshirt_legs_view", "absent"), ("offscreen_simulation", "loose_tshirt", "matters"),
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench effects", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=8, help="simulated frames per scene (default 8)")
    parser.add_argument("--edge", type=float, default=0.06, help="garment edge length, m (default 0.06)")
    parser.add_argument("--config", type=Path, default=None,
                        help="YAML of EffectsConfig overrides (default: the EffectsConfig defaults)")
    parser.add_argument("--out", type=Path, default=Path("out/bench/effects.png"))
    args = parser.parse_args(argv)
    if args.frames < 2:
        parser.error("--frames must be >= 2")
    import torch
    from tqdm import tqdm

    from cha_core.physics import SolverConfig

    torch.set_num_threads(min(2, os.cpu_count() or 1))
    auto = config_from_yaml(EffectsConfig, args.config, "effects") if args.config else EffectsConfig()
    if any(value is not None for value in auto.force.values()):
        parser.error(f"{args.config} forces effects; the benchmark needs the planner's own decisions")
    solver_config = SolverConfig(tolerance=0.1, max_iterations=60)
    started = time.perf_counter()
    scenes, canonical = build_scenes(args.frames, args.edge)
    settled = {}
    for scene in tqdm(scenes.values(), desc="settling garments on each scene's first pose"):
        key = (scene.motion, tuple(g.name for g in scene.garments))
        if key not in settled:
            settled[key] = settle(scene, solver_config)
        scene.start = settled[key]
    print(f"scenes built in {time.perf_counter() - started:.1f} s; garment vertices: "
          + ", ".join(f"{g.name} {len(g.mesh.vertices)}" for g in scenes["tshirt_over_undershirt"].garments
                      + scenes["two_layers_apart"].garments + scenes["loose_tshirt"].garments))
    rows, auto_runs = [], {}
    for effect, scene_name, case in tqdm(CASES, desc="effects cases"):
        scene = scenes[scene_name]
        base = auto.with_force(**(scene.force or {}))
        kept_configs = {e: base.with_force(**{e: True}) for e in dict.fromkeys(e for e, _, _ in CASES)}
        if scene_name not in auto_runs:
            auto_runs[scene_name] = run_scene(scene, base, solver_config, canonical, kept_configs)
        planned, agreeing = auto_runs[scene_name]
        keeps = agreeing[effect] == args.frames
        # the run with the effect forced on is the planned run itself wherever the planner keeps it
        reference = planned if keeps else run_scene(scene, kept_configs[effect], solver_config, canonical)[0]
        other = planned if case == "absent" else run_scene(scene, base.with_force(**{effect: False}),
                                                           solver_config, canonical)[0]
        analysis = analyze_garments(canonical.vertices, canonical.faces, scene.garments, auto)
        rows.append({
            "effect": effect, "case": case,
            "scene": scene_name + "".join(f" ({key} {'on' if on else 'off'})" for key, on in (scene.force or {}).items()),
            "planner": "keeps" if keeps else ("drops" if agreeing[effect] == 0 else
                                              f"keeps {agreeing[effect]}/{args.frames}"),
            "compared": "planned" if case == "absent" else "forced off", "modes": other.modes(),
            "ref_ms": reference.ms / args.frames, "ms": other.ms / args.frames,
            "eps_g": geometric_error_mm(other, reference),
            "view_eps_g": geometric_error_mm(other, reference, scene.camera) if scene.camera is not None else None,
            "layer": layer_violation_percent(other, scene, analysis) if analysis.overlaps else None,
            "ref_layer": layer_violation_percent(reference, scene, analysis) if analysis.overlaps else None,
            "kept": reference.kept_per_frame() if effect == "separation" else None,
            "body": body_collision_percent(other, scene)})
    print_table(rows, args)
    plot(rows, args.out)
    print(f"wrote {args.out}; total {time.perf_counter() - started:.0f} s")
    return 0


def saved_percent(row: dict) -> str:
    return f"{100.0 * (1.0 - row['ms'] / row['ref_ms']) if row['ref_ms'] > 0 else 0.0:.0f}%"


EFFECT_COLUMNS = [
    Column("effect", "effect", width=21, align="<"), Column("scene", "scene", width=29, align="<"),
    Column("case", "case", width=8, align="<"), Column("planner", "planner", width=8, align="<"),
    Column("vs full", "compared", width=10, align="<"), Column("full ms", "ref_ms", ".0f", 8),
    Column("ms", "ms", ".0f", 8), Column("saved", saved_percent, width=6), Column("ε_g mm", "eps_g", ".2f", 7),
    Column("view ε_g", "view_eps_g", ".2f", 8),
    Column("layer %", lambda row: None if row["layer"] is None else f"{row['layer']:.1f}/{row['ref_layer']:.1f}",
           width=11),
    Column("kept", "kept", ".0f", 5), Column("ε_c %", "body", ".2f", 6), Column("modes", "modes", align="<")]


def print_table(rows: list[dict], args) -> None:
    print(f"\nfull = the same scene with the effect forced on; {args.frames} frames at 30 fps, "
          f"garment edge {args.edge} m, CPU ms per frame (the stepper's step: plan + garment updates)")
    print(format_table(EFFECT_COLUMNS, rows))
    print("layer %: compared / full; kept: outer vertices the full run's joint solve kept outside the inner "
          "garment, mean per frame; ε_c: GAPS collision rate of the compared run, last frame")


def plot(rows: list[dict], path: Path) -> None:
    labels = [f"{row['effect']}\n{row['scene']} ({row['case']})" for row in rows]
    positions = np.arange(len(rows))
    with saved_figure(path, 1, 2, dpi=110, figsize=(14, 0.55 * len(rows) + 2), sharey=True) as (
            figure, (time_axis, error_axis)):
        time_axis.barh(positions - 0.2, [row["ref_ms"] for row in rows], 0.4, label="effect on (full)")
        time_axis.barh(positions + 0.2, [row["ms"] for row in rows], 0.4, label="planned (absent) / forced off (matters)")
        time_axis.set_xlabel("CPU ms per frame (stepper step)")
        time_axis.set_yticks(positions, labels, fontsize=7)
        time_axis.invert_yaxis()
        time_axis.legend(fontsize=7)
        colours = ["tab:green" if row["case"] == "absent" else "tab:red" for row in rows]
        # with a viewer camera the error that counts is the one the viewer sees
        error_axis.barh(positions, [row["eps_g"] if row["view_eps_g"] is None else row["view_eps_g"] for row in rows],
                        color=colours)
        error_axis.set_xlabel("ε_g vs full, mm (in view where a camera is set; green: planner drops it, "
                              "red: cost of forcing it off)", fontsize=8)
        figure.suptitle("Scene effects planner: time saved and error cost")


if __name__ == "__main__":
    raise SystemExit(main())
