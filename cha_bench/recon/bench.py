"""`cha bench recon`: reconstruction accuracy and time on held-out synthetic subjects and on the
real Vlasic samba meshes (Tables II and IV analogues).

Metrics (ICON/ECON evaluator definitions, ../shared/ENVIRONMENT.md):
* P2S (cm): 1,000 points sampled on the ground truth, mean distance to the reconstruction;
* Chamfer (cm): mean of P2S and the reverse (1,000 points on the reconstruction);
* normal: both meshes' normals rendered from 4 views (yaw 0/90/180/270) at 512², colours
  (n + 1)/2 on black, squared difference summed over RGB and averaged over all pixels per
  view, summed over the 4 views.

Synthetic subjects (data/recon_test): in the canonical frame, against the subject's
ground-truth outer surface (cha_core.recon.groundtruth); frames k = 0..N-1 take view k V / N
of pose k mod P, so several poses and yaws are mixed, as keyframes are; the body prior is the
subject's true body. Samba (cha_bench.recon.samba): the anny body is fitted to the scans
(the stand-in for HPS), the scans are rendered from orbit views, and the canonical
reconstruction is posed back by LBS into every pool frame and compared with that real mesh.

Rows: the body alone (no clothing), single frame, multi-frame average pooling and attention
for N frames, with seconds per subject beside the accuracy (normal prediction + image
features + coarse-to-fine surface + skinning; the body prior renders are not counted), and
the grid sweep (attention, N = --sweep-frames). The predicted normal maps are cached per
subject and keyframe set (NormalCache): rows that share a set predict once, and each counts
the prediction's seconds.

    cha bench recon [--data data/recon_test/recon] [--subjects 0 (all)] [--frames 1,3,5,7]
                    [--resolutions 128,256,384] [--sweep-subjects 2] [--samba DIR | --samba '']
                    [--out out/bench/recon]
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import igl
import numpy as np
import torch
from tqdm import tqdm

from cha_core.data.loaders import ReconDataset
from cha_core.recon.dataset import PrepareConfig, SubjectCache, prepare_set
from cha_core.recon.groundtruth import ClothedSurface
from cha_bench.common import Column, ResultCache, format_table, missing_data, saved_figure
from cha_bench.recon.samba import (SAMBA_DIR, fit_body, keyframe_choice, load_samba, pool_frames,
                                   render_views, samba_frames)
from cha_core.recon.reconstruct import WEIGHTS_DIR, BodyPrior, ReconstructedMesh, Reconstructor, make_keyframes
from cha_core.recon.surface import ExtractionConfig
from cha_core.render import Mesh, Renderer, orbit_camera

# ICON's P2S / Chamfer estimate each mean distance from 1,000 samples; their sampling noise alone
# is ±0.05 cm on a subject here, so the bench uses 10,000 (the same means, ±0.015 cm).
METRIC_SAMPLES = 10_000
NORMAL_VIEWS_RAD = (0.0, 0.5 * np.pi, np.pi, 1.5 * np.pi)


def mesh_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) distance (m) of points (N, 3) to a triangle mesh."""
    squared = igl.point_mesh_squared_distance(np.ascontiguousarray(points, np.float64),
                                              np.ascontiguousarray(vertices, np.float64),
                                              np.ascontiguousarray(faces, np.int64))[0]
    return np.sqrt(np.maximum(squared, 0.0))


def normal_views(renderer: Renderer, meshes: list[tuple[np.ndarray, np.ndarray]], reference_vertices: np.ndarray,
                 resolution: int = 512) -> list[list[np.ndarray]]:
    """(n + 1)/2 normal colours (H, W, 3) on black of each mesh from the 4 ICON views (yaw
    0/90/180/270 around the reference's box): one list of 4 images per mesh."""
    low, high = reference_vertices.min(axis=0), reference_vertices.max(axis=0)
    centre, extent = 0.5 * (low + high), float(np.max(high - low))
    cameras = [orbit_camera(centre, yaw, 0.6 * extent / np.tan(np.deg2rad(20.0)), resolution, resolution)
               for yaw in NORMAL_VIEWS_RAD]
    views = []
    for vertices, faces in meshes:
        scene = [Mesh(np.asarray(vertices, np.float32), np.asarray(faces))]
        outputs = [renderer.render(scene, camera, channels=("normal", "depth")) for camera in cameras]
        views.append([np.where((o.depth > 0)[..., None], (o.normal + 1.0) / 2.0, 0.0) for o in outputs])
    return views


def normal_error(renderer: Renderer, vertices: np.ndarray, faces: np.ndarray, reference_vertices: np.ndarray,
                 reference_faces: np.ndarray, resolution: int = 512) -> float:
    """ICON normal error: sum over 4 views of the per-pixel mean of the squared (n + 1)/2 colour
    difference (summed over RGB)."""
    predicted, reference = normal_views(renderer, [(vertices, faces), (reference_vertices, reference_faces)],
                                        reference_vertices, resolution)
    return float(sum(((p - r) ** 2).sum(axis=-1).mean() for p, r in zip(predicted, reference)))


def save_comparison(renderer: Renderer, meshes: dict[str, tuple[np.ndarray, np.ndarray]],
                    reference_vertices: np.ndarray, path: Path) -> Path:
    """PNG grid: one row of 4 normal views per named mesh."""
    rows = normal_views(renderer, list(meshes.values()), reference_vertices, resolution=256)
    image = np.concatenate([np.concatenate(row, axis=1) for row in rows], axis=0)
    with saved_figure(path, dpi=100, figsize=(10, 2.6 * len(rows))) as (figure, axis):
        axis.imshow(image)
        axis.set_yticks([256 * (index + 0.5) for index in range(len(rows))], list(meshes))
        axis.set_xticks([256 * (index + 0.5) for index in range(4)], ["front", "left", "back", "right"])
    return path


def evaluate_mesh(renderer: Renderer, vertices: np.ndarray, faces: np.ndarray, truth: ClothedSurface,
                  seed: int) -> dict[str, float]:
    """P2S (cm), Chamfer (cm) and normal error of a mesh against a ground-truth surface; the
    surface samples come from `seed`, so rows scored with one seed share their ground-truth points."""
    rng = np.random.default_rng(seed)
    truth_points, _ = truth.sample(rng, METRIC_SAMPLES)
    p2s = float(mesh_distance(truth_points, vertices, faces).mean())
    predicted = ClothedSurface(vertices, faces)
    reverse = float(mesh_distance(predicted.sample(rng, METRIC_SAMPLES)[0], truth.vertices, truth.outer_faces).mean())
    return {"p2s_cm": 100.0 * p2s, "chamfer_cm": 100.0 * 0.5 * (p2s + reverse),
            "normal": normal_error(renderer, vertices, faces, truth.vertices, truth.outer_faces)}


def normal_map_errors(normal_net, cache: SubjectCache, subjects: list[int]) -> dict[str, float]:
    """Held-out normal maps: mean L1 (summed over xyz) inside the ground-truth silhouette of the
    body prior and of NormalNet, and NormalNet's silhouette IoU."""
    sums = {"prior_l1": 0.0, "net_l1": 0.0, "intersection": 0.0, "union": 0.0, "pixels": 0.0}
    with torch.no_grad():
        for subject in subjects:
            frames = cache.keyframes(subject, list(range(cache.frame_count(subject))))
            truth, mask = frames.normal[:, :3], frames.normal[:, 3:] > 0.5
            predicted = normal_net.predict(frames)
            silhouette = predicted[:, 3:] > 0.5
            sums["prior_l1"] += float(((frames.body_normal - truth).abs().sum(1, keepdim=True) * mask).sum())
            sums["net_l1"] += float(((predicted[:, :3] - truth).abs().sum(1, keepdim=True) * mask).sum())
            sums["intersection"] += float((silhouette & mask).sum())
            sums["union"] += float((silhouette | mask).sum())
            sums["pixels"] += float(mask.sum())
    return {"prior_l1": sums["prior_l1"] / sums["pixels"], "net_l1": sums["net_l1"] / sums["pixels"],
            "silhouette_iou": sums["intersection"] / max(sums["union"], 1.0)}


def frame_choice(count: int, poses: int, views: int) -> list[int]:
    """Flat frame indices of N keyframes: view k V / N of pose k mod P."""
    return [(k % poses) * views + (k * views) // count for k in range(count)]


def coarse_for(resolution: int, smallest: int = 32) -> int:
    """The coarse grid of a coarse-to-fine extraction: the smallest resolution / 2^k that is
    at least `smallest` (the resolution itself when it is smaller), e.g. 128 -> 32, 384 -> 48."""
    if resolution < 4:
        raise ValueError(f"resolution must be >= 4, got {resolution}")
    coarse = resolution
    while coarse % 2 == 0 and coarse // 2 >= smallest:
        coarse //= 2
    return coarse


def pose_sparse(vertices: np.ndarray, bones: np.ndarray, weights: np.ndarray, skinning: np.ndarray) -> np.ndarray:
    """LBS of canonical vertices (N, 3) with sparse skin weights (bones, weights (N, K)) by one
    frame's skinning matrices (B, 4, 4): posed vertices (N, 3) float64."""
    vertices = np.asarray(vertices, np.float64)
    if bones.shape != weights.shape or len(bones) != len(vertices):
        raise ValueError(f"bones {bones.shape} and weights {weights.shape} must be ({len(vertices)}, K)")
    blended = np.einsum("nk,nkij->nij", np.asarray(weights, np.float64), np.asarray(skinning, np.float64)[bones])
    return np.einsum("nij,nj->ni", blended[:, :3, :3], vertices) + blended[:, :3, 3]


class NormalCache:
    """Predicted normal maps (F, 4, h, w) per (subject, keyframe set), with the seconds the
    prediction took: the rows of one set (average, attention, grid sweep) predict once and
    each row still counts the prediction in its seconds."""

    def __init__(self, normal_net):
        self.normal_net = normal_net
        self.results = ResultCache(in_memory=True)

    @property
    def predictions(self) -> int:
        return self.results.misses

    def fill(self, key: tuple, frames) -> float:
        """Set frames.normal from the cache (predicting on a miss); returns the seconds."""
        def predict() -> tuple[torch.Tensor, float]:
            started = time.perf_counter()
            with torch.no_grad():
                predicted = self.normal_net.predict(frames)
            return predicted, time.perf_counter() - started

        frames.normal, seconds = self.results.get("normals", key, predict)
        return seconds


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cha bench recon", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/recon_test/recon",
                        help="held-out recon set (cha data recon; '' to leave the synthetic subjects out)")
    parser.add_argument("--subjects", type=int, default=0, help="synthetic subjects (0: all of the set)")
    parser.add_argument("--first-subject", type=int, default=0, help="index of the first synthetic subject "
                        "(to continue an interrupted run)")
    parser.add_argument("--frames", default="1,3,5,7", help="keyframe counts N")
    parser.add_argument("--resolution", type=int, default=128, help="marching-cubes grid of the N rows")
    parser.add_argument("--resolutions", default="128,256,384", help="grid sweep (attention, --sweep-frames)")
    parser.add_argument("--sweep-frames", type=int, default=5, help="N of the grid sweep")
    parser.add_argument("--sweep-subjects", type=int, default=2, help="synthetic subjects of the grid sweep")
    parser.add_argument("--samba", default=str(SAMBA_DIR), help="Vlasic samba meshes ('' to leave them out)")
    parser.add_argument("--samba-pool", type=int, default=7, help="samba frames used as keyframe poses")
    parser.add_argument("--samba-views", type=int, default=8, help="orbit views rendered per samba frame")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--weights", default=str(WEIGHTS_DIR), help="folder with normal_net.pt, implicit.pt, "
                        "implicit_average.pt")
    parser.add_argument("--out", default="out/bench/recon")
    return parser


def _method_rows(totals: dict[tuple, list[dict]]) -> list[dict]:
    return [{"method": name, "frames": count, "subjects": len(results),
             **{key: float(np.mean([r[key] for r in results])) for key in results[0]}}
            for (name, count), results in totals.items()]


METHOD_COLUMNS = [Column("method", "method", width=14, align="<"), Column("N", "frames", "d", 3),
                  Column("P2S cm", "p2s_cm", ".2f", 8), Column("Chamfer cm", "chamfer_cm", ".2f", 11),
                  Column("normal", "normal", ".3f", 8), Column("s/subject", "seconds", ".1f", 10),
                  Column("normals s", lambda row: row.get("normals_s", 0.0), ".2f", 10),
                  Column("surface s", lambda row: row.get("surface_s", 0.0), ".1f", 10)]
GRID_COLUMNS = [Column("grid", lambda row: f"{row['resolution']}³", width=6),
                Column("coarse", lambda row: f"{coarse_for(row['resolution'])}³", width=7),
                Column("P2S cm", "p2s_cm", ".2f", 8), Column("Chamfer cm", "chamfer_cm", ".2f", 11),
                Column("normal", "normal", ".3f", 8), Column("s/subject", "seconds", ".1f", 10),
                Column("SDF points", "evaluations", ".0f", 11)]


def _plot(rows: dict[str, list[dict]], sweep: list[dict], path: Path) -> Path:
    with saved_figure(path, 1, 3, dpi=110, figsize=(16, 4.4)) as (figure, (accuracy, timing, grid)):
        for (subject_set, set_rows), style in zip(rows.items(), ("-", "--")):
            for method, colour in (("average", "C1"), ("attention", "C0")):
                chosen = sorted((row for row in set_rows if row["method"] in (method, "single frame")),
                                key=lambda row: row["frames"])
                counts = [row["frames"] for row in chosen]
                accuracy.plot(counts, [row["chamfer_cm"] for row in chosen], "o" + style, color=colour,
                              label=f"{subject_set} {method}")
                timing.plot(counts, [row["seconds"] for row in chosen], "o" + style, color=colour,
                            label=f"{subject_set} {method}")
            body = [row for row in set_rows if row["method"] == "body only"]
            if body:
                accuracy.axhline(body[0]["chamfer_cm"], color="0.5", linestyle=style, label=f"{subject_set} body only")
        timing.axhline(60.0, color="C3", linestyle=":", label="goal 60 s (N = 5)")
        accuracy.set(xlabel="keyframes N", ylabel="Chamfer (cm)", title="accuracy vs keyframes")
        timing.set(xlabel="keyframes N", ylabel="seconds per subject", title="modelling time vs keyframes")
        accuracy.legend(fontsize=7)
        timing.legend(fontsize=7)
        if sweep:
            grid.plot([row["seconds"] for row in sweep], [row["chamfer_cm"] for row in sweep], "o-", label="Chamfer")
            grid.plot([row["seconds"] for row in sweep], [row["p2s_cm"] for row in sweep], "s--", label="P2S")
            for row in sweep:
                grid.annotate(f"{row['resolution']}³", (row["seconds"], row["chamfer_cm"]))
            grid.legend(fontsize=7)
        else:
            grid.text(0.5, 0.5, "no grid sweep in this run", ha="center", transform=grid.transAxes)
        grid.set(xlabel="seconds per subject", ylabel="cm", title="grid resolution: accuracy costs time")
    return path


def _reconstruct(reconstructor: Reconstructor, frames, body: BodyPrior, resolution: int, normal_seconds: float
                 ) -> tuple[ReconstructedMesh, dict[str, float]]:
    reconstructor.extraction = ExtractionConfig(resolution=resolution, coarse=coarse_for(resolution))
    started = time.perf_counter()
    mesh = reconstructor.reconstruct(frames, body)
    seconds = time.perf_counter() - started + normal_seconds
    return mesh, {"seconds": seconds, "normals_s": normal_seconds, "surface_s": mesh.seconds["surface"],
                  "evaluations": float(mesh.evaluations)}


def _report(label: str, method: str, count: int, resolution: int, result: dict) -> None:
    print(f"  {label} {method} N={count} grid {resolution}: P2S {result['p2s_cm']:.2f} cm, "
          f"Chamfer {result['chamfer_cm']:.2f} cm, normal {result['normal']:.3f}, {result['seconds']:.1f} s "
          f"(normals {result['normals_s']:.2f} s, surface {result['surface_s']:.1f} s)", flush=True)


def _methods(count: int) -> tuple[str, ...]:
    return ("attention",) if count == 1 else ("average", "attention")


def _row_name(method: str, count: int) -> str:
    return "single frame" if count == 1 else method


def synthetic_rows(args, renderer: Renderer, reconstructors: dict[str, Reconstructor], normals: NormalCache,
                   image_size: int) -> tuple[dict, dict, SubjectCache, list[int], Path | None]:
    """Held-out synthetic subjects: canonical reconstruction vs the canonical ground truth."""
    frame_counts = [int(value) for value in args.frames.split(",")]
    resolutions = [int(value) for value in args.resolutions.split(",")]
    cache = SubjectCache(prepare_set(args.data, replace(PrepareConfig(), image_size=image_size)))
    dataset = ReconDataset(args.data)
    last = len(cache) if args.subjects <= 0 else min(args.first_subject + args.subjects, len(cache))
    subjects = list(range(args.first_subject, last))
    if not subjects:
        raise SystemExit(f"no synthetic subjects from index {args.first_subject} in {args.data} ({len(cache)})")
    totals: dict[tuple, list[dict]] = {}
    sweep_totals: dict[int, list[dict]] = {}
    comparison = None
    for subject in tqdm(subjects, desc="synthetic subjects", unit="subject"):
        source = dataset[subject]
        truth = ClothedSurface(source["canonical_vertices"], source["faces"])
        arrays = cache.subjects[subject]
        body = BodyPrior(arrays["body_vertices"], arrays["body_faces"], arrays["skin_bones"],
                         arrays["skin_weights"], arrays["skinning"].shape[1])
        poses, views = arrays["rgb"].shape[:2]
        totals.setdefault(("body only", 0), []).append(
            {**evaluate_mesh(renderer, body.vertices, body.faces, truth, subject), "seconds": 0.0})

        def run(method: str, count: int, resolution: int) -> tuple[dict, ReconstructedMesh]:
            choice = frame_choice(count, poses, views)
            frames = cache.keyframes(subject, choice)
            normal_seconds = normals.fill((cache.names[subject], tuple(choice)), frames)
            mesh, timing = _reconstruct(reconstructors[method], frames, body, resolution, normal_seconds)
            result = {**evaluate_mesh(renderer, mesh.vertices, mesh.faces, truth, subject), **timing}
            _report(f"subject {subject}", method, count, resolution, result)
            return result, mesh

        for count in frame_counts:
            for method in _methods(count):
                result, mesh = run(method, count, args.resolution)
                totals.setdefault((_row_name(method, count), count), []).append(result)
                if method == "attention" and count == args.sweep_frames and subject < args.sweep_subjects:
                    sweep_totals.setdefault(args.resolution, []).append(result)
                if method == "attention" and count == max(frame_counts) and subject == subjects[0]:
                    comparison = save_comparison(renderer, {
                        "ground truth": (truth.vertices, truth.outer_faces),
                        f"attention N={count}": (mesh.vertices, mesh.faces), "body only": (body.vertices, body.faces)},
                        truth.vertices, Path(args.out) / f"recon_subject{subject}.png")
        if subject < args.sweep_subjects:
            for resolution in resolutions:
                if resolution != args.resolution or args.sweep_frames not in frame_counts:
                    sweep_totals.setdefault(resolution, []).append(run("attention", args.sweep_frames, resolution)[0])
    return totals, sweep_totals, cache, subjects, comparison


def samba_rows(args, renderer: Renderer, reconstructors: dict[str, Reconstructor], normals: NormalCache,
               image_size: int) -> tuple[dict, dict, Path]:
    """The real samba meshes: body fit, renders, reconstruction posed back into every pool frame."""
    directory = Path(args.samba)
    frame_counts = [count for count in (int(value) for value in args.frames.split(",")) if count <= args.samba_pool]
    pool = pool_frames(samba_frames(directory), args.samba_pool)
    started = time.perf_counter()
    fit = fit_body(pool, directory=directory)
    fit_seconds = time.perf_counter() - started
    views = render_views(renderer, fit, pool, args.samba_views, 256, directory=directory)
    body = BodyPrior.from_avatar(fit.avatar)
    truths = [ClothedSurface(*load_samba(frame, directory)) for frame in pool]
    def evaluate_posed(vertices: np.ndarray, faces: np.ndarray, bones: np.ndarray, weights: np.ndarray) -> dict:
        results = [evaluate_mesh(renderer, pose_sparse(vertices, bones, weights, fit.skinning[index]), faces, truth,
                                 index) for index, truth in enumerate(truths)]
        return {key: float(np.mean([result[key] for result in results])) for key in results[0]}

    totals: dict[tuple, list[dict]] = {("body only", 0): [{**evaluate_posed(
        body.vertices, body.faces, body.skin_bones, body.skin_weights), "seconds": 0.0}]}
    keyframe_seconds = {}
    largest = None
    for count in frame_counts:
        choice = keyframe_choice(count, len(pool), args.samba_views)
        pose_index = [pose for pose, _ in choice]
        for method in _methods(count):
            started = time.perf_counter()
            frames = make_keyframes(renderer, body, np.stack([views.rgb[pose, view] for pose, view in choice]),
                                    [views.cameras[pose][view] for pose, view in choice], fit.global_orient[pose_index],
                                    fit.body_pose[pose_index], fit.transl[pose_index], image_size)
            keyframe_seconds[count] = time.perf_counter() - started
            normal_seconds = normals.fill(("samba", tuple(choice)), frames)
            mesh, timing = _reconstruct(reconstructors[method], frames, body, args.resolution, normal_seconds)
            result = {**evaluate_posed(mesh.vertices, mesh.faces, mesh.skin_bones, mesh.skin_weights), **timing}
            _report("samba", method, count, args.resolution, result)
            totals.setdefault((_row_name(method, count), count), []).append(result)
            if method == "attention" and count == max(frame_counts):
                largest = (count, mesh)
    count, mesh = largest
    comparison = save_comparison(renderer, {
        f"samba frame {pool[0]}": (truths[0].vertices, truths[0].outer_faces),
        f"attention N={count}, posed back": (pose_sparse(mesh.vertices, mesh.skin_bones, mesh.skin_weights,
                                                        fit.skinning[0]), mesh.faces),
        "fitted body": (fit.posed_body(0), body.faces)}, truths[0].vertices, Path(args.out) / "recon_samba.png")
    info = {"pool": pool, "phenotype": fit.phenotype, "fit_seconds": fit_seconds,
            "scan_to_body_cm": 100.0 * fit.scan_to_body_m, "body_to_scan_cm": 100.0 * fit.body_to_scan_m,
            "keyframe_seconds": keyframe_seconds}
    return totals, info, comparison


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    reconstructors = {fusion: Reconstructor.shipped(fusion, args.weights) for fusion in ("attention", "average")}
    image_size = torch.load(Path(args.weights) / "implicit.pt", map_location="cpu",
                            weights_only=False)["recipe"]["prepare"]["image_size"]
    normals = NormalCache(reconstructors["attention"].normal_net)
    if args.samba and not Path(args.samba).is_dir():
        print(missing_data(Path(args.samba), "samba rows"))
        args.samba = ""
    if not args.data and not args.samba:
        raise SystemExit("nothing to bench: --data and --samba are both empty")
    with Renderer() as renderer:
        synthetic = synthetic_rows(args, renderer, reconstructors, normals, image_size) if args.data else None
        samba = samba_rows(args, renderer, reconstructors, normals, image_size) if args.samba else None
    rows, sweep_totals, plots, subjects = {}, {}, [], []
    print(f"\nrecon bench: grid {args.resolution}³, {torch.get_num_threads()} torch threads, normal maps predicted "
          f"{normals.predictions} times")
    if synthetic is not None:
        totals, sweep_totals, cache, subjects, comparison = synthetic
        rows["synthetic"] = _method_rows(totals)
        print(format_table(METHOD_COLUMNS, rows["synthetic"], f"{len(subjects)} held-out synthetic subjects of "
                           f"{args.data} (canonical mesh vs canonical ground truth)", rule=False))
        maps = normal_map_errors(reconstructors["attention"].normal_net, cache, subjects)
        print(f"\nnormal maps of those subjects' {sum(cache.frame_count(s) for s in subjects)} frames "
              f"({image_size} px), L1 of xyz inside the true silhouette: body prior {maps['prior_l1']:.3f}, "
              f"NormalNet {maps['net_l1']:.3f}; NormalNet silhouette IoU {maps['silhouette_iou']:.3f}")
        plots.append(comparison)
    if samba is not None:
        samba_totals, info, samba_comparison = samba
        rows["samba"] = _method_rows(samba_totals)
        print(f"\nsamba (real, Vlasic): pool frames {info['pool']}, {args.samba_views} views each; anny body fitted "
              f"to the scans (phenotype {info['phenotype']}, {info['fit_seconds']:.0f} s): scan-to-body "
              f"{np.mean(info['scan_to_body_cm']):.2f} cm, body-to-scan {np.mean(info['body_to_scan_cm']):.2f} cm "
              f"(mean over the pool frames); keyframe set-up (body prior renders) "
              + ", ".join(f"N={n} {s:.2f} s" for n, s in info["keyframe_seconds"].items()))
        print(format_table(METHOD_COLUMNS, rows["samba"], "samba (canonical mesh posed back into each pool frame vs "
                           "that real mesh, mean over the pool)", rule=False))
        plots.append(samba_comparison)
    sweep = [{"resolution": resolution, **{key: float(np.mean([r[key] for r in results])) for key in results[0]}}
             for resolution, results in sorted(sweep_totals.items())]
    if sweep:
        swept = sum(subject < args.sweep_subjects for subject in subjects)
        print("\n" + format_table(GRID_COLUMNS, sweep, f"grid sweep (attention, N = {args.sweep_frames}, {swept} "
                                   "synthetic subjects)", rule=False))
    plot = _plot(rows, sweep, Path(args.out) / "recon.png")
    print("plots: " + ", ".join(str(path) for path in [plot, *plots] if path is not None))
    return 0
