"""`cha bench cloth --part segmentation`: Table V analogue, garment labels from 1 / 3 / 5 ... keyframes.

Held-out synthetic subjects (bench seed, not the training set's): each is rendered in the A-pose
and `poses` clip poses from `views` orbit cameras. For K keyframes chosen among those frames by
the frame selector's yaw coverage (cha_core.selection.coverage), the 2D network segments the K
images, Eq. 8 labels the canonical mesh's vertices (cha_core.separation.classify) and the labelled
mesh, posed and rendered, is compared with the renderer's ground-truth label maps in every
frame ("all") and in the frames that were not keyframes ("held-out"). Ground-truth label maps
as the probabilities give the projection's own ceiling. Knobs swept against time: the number of
keyframes, the cleanup (majority vote + island merging) and test-time mirroring of the network.

The canonical mesh is the data engine's clothed subject (body + garments merged) in its
canonical pose, skinned with its own weights, until the reconstruction stage exists. Its body
vertices under the garments are never visible, so they do not change the projected labels.

mIoU / mAcc are over the foreground classes (skin, hair = scalp, upper, lower, dress, shoes =
feet) present, from the confusion summed over all images; background is left out because the
mesh's silhouette is exact. "2D network" is the network's own per-pixel score on all frames.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from cha_bench.common import Column, format_table, saved_figure
from cha_core.separation.classify import (ClassifyConfig, KeyframeView, label_vertices, one_hot_probabilities,
                                          pose_into_keyframes, vertex_class_scores)
from cha_core.metrics.segmentation import confusion_matrix, segmentation_scores
from cha_core.separation.seg_model import CLASS_COUNT
from cha_core.separation.segmentation import DEFAULT_WEIGHTS, Segmenter, projected_box
from cha_core.data.frames import orbit_cameras, sample_poses
from cha_core.data.sets import item_seed
from cha_core.data.subjects import make_subject
from cha_core.render import Camera, Mesh, Renderer, SEMANTIC_CLASSES
from cha_core.selection.coverage import choose_covering
from cha_core.selection.yaw import yaw_from_global_orient

BENCH_SEED = 2026


@dataclass
class BenchFrame:
    """One rendered frame of a bench subject."""

    pose: int
    camera: Camera
    rgb: np.ndarray
    labels: np.ndarray
    yaw: float


@dataclass
class BenchSubject:
    vertices: np.ndarray
    faces: np.ndarray
    posed: list[np.ndarray]
    frames: list[BenchFrame]
    outfit: list[str]


def camera_yaw(global_orient: np.ndarray, camera: Camera) -> float:
    """Yaw of the body as the camera sees it (0: facing the camera)."""
    world = Rotation.from_rotvec(np.asarray(global_orient, np.float64)).as_matrix()
    in_camera = Rotation.from_matrix(np.asarray(camera.rotation, np.float64) @ world).as_rotvec()
    return yaw_from_global_orient(in_camera, "camera")


def render_bench_subject(renderer: Renderer, index: int, poses: int, views: int, resolution: int,
                         seed: int = BENCH_SEED) -> BenchSubject:
    subject_seed = item_seed(seed, "seg", index)
    subject = make_subject(subject_seed, f"bench-{index}")
    rng = np.random.default_rng([subject_seed, 1])
    pose_samples = sample_poses(rng, subject, poses)
    posed = pose_into_keyframes(subject.avatar, [pose.params for pose in pose_samples])
    splits = np.cumsum(subject.part_counts)[:-1]
    frames = []
    for pose_index, (pose, vertices) in enumerate(zip(pose_samples, posed)):
        for camera in orbit_cameras(rng, vertices, views, resolution):
            output = renderer.render(subject.scene(np.split(vertices, splits)), camera, subject.appearance,
                                     channels=("rgb", "labels"))
            frames.append(BenchFrame(pose_index, camera, output.rgb, output.labels,
                                     camera_yaw(pose.params.global_orient, camera)))
    return BenchSubject(subject.canonical_vertices(), subject.merged_faces().astype(np.int64), posed, frames,
                        list(subject.meta["outfit"]))


def choose_keyframes(frames: list[BenchFrame], count: int) -> list[int]:
    """Frame indices of `count` keyframes covering the body's yaw (the frame selector's choice)."""
    yaws = np.array([frame.yaw for frame in frames])
    choice = choose_covering(yaws, np.ones(len(frames)), np.arange(len(frames)), count)
    return sorted(int(position) for position in choice.positions)


def projected_confusions(renderer: Renderer, subject: BenchSubject, labels: np.ndarray) -> np.ndarray:
    """(frames, C, C) confusion of the labelled mesh rendered into each frame against its label map."""
    confusions = []
    for frame in subject.frames:
        mesh = Mesh(vertices=subject.posed[frame.pose], faces=subject.faces, labels=labels, two_sided=True)
        predicted = renderer.render([mesh], frame.camera, channels=("labels",)).labels
        confusions.append(confusion_matrix(predicted, frame.labels))
    return np.stack(confusions)


@dataclass
class Row:
    source: str
    keyframes: int
    cleanup: bool
    mirror: bool
    all_scores: dict
    held_out_scores: dict
    segment_ms: float
    classify_ms: float


def run_bench(subjects: int, poses: int, views: int, resolution: int, keyframe_counts: tuple[int, ...],
              weights: Path, progress: bool = True) -> tuple[list[Row], dict, list[str]]:
    from tqdm import tqdm

    segmenter, mirrored = Segmenter.load(weights), Segmenter.load(weights, mirror=True)
    # (label maps, keyframes, cleanup, test-time mirror)
    settings = [("network", count, True, False) for count in keyframe_counts]
    settings += [("network", max(keyframe_counts), True, True), ("network", max(keyframe_counts), False, False)]
    settings += [("ground truth", count, True, False) for count in keyframe_counts]
    totals = {setting: [np.zeros((CLASS_COUNT, CLASS_COUNT), np.int64), np.zeros((CLASS_COUNT, CLASS_COUNT),
                                                                                   np.int64), 0.0, 0.0]
              for setting in settings}
    network_confusion = np.zeros((CLASS_COUNT, CLASS_COUNT), np.int64)
    outfits = []
    with Renderer() as renderer:
        for index in tqdm(range(subjects), desc="bench cloth segmentation", unit="subject", disable=not progress):
            subject = render_bench_subject(renderer, index, poses, views, resolution)
            outfits.append("+".join(subject.outfit))
            started = time.perf_counter()
            boxes = [projected_box(subject.posed[frame.pose], frame.camera) for frame in subject.frames]
            network = segmenter.predict_batch([frame.rgb for frame in subject.frames], boxes)
            per_image_ms = 1e3 * (time.perf_counter() - started) / len(subject.frames)
            for frame, probabilities in zip(subject.frames, network):
                network_confusion += confusion_matrix(probabilities.argmax(axis=0), frame.labels)
            for source, count, cleanup, mirror in settings:
                chosen = choose_keyframes(subject.frames, count)
                config = ClassifyConfig() if cleanup else ClassifyConfig(smoothing_iterations=0,
                                                                         min_region_vertices=0)
                if source == "network":
                    started = time.perf_counter()
                    probabilities = (mirrored if mirror else segmenter).predict_batch([subject.frames[i].rgb for i in chosen],
                                                            [boxes[i] for i in chosen])
                    segment_ms = 1e3 * (time.perf_counter() - started)
                else:
                    probabilities = [one_hot_probabilities(subject.frames[i].labels) for i in chosen]
                    segment_ms = 0.0
                views_in = [KeyframeView(subject.posed[subject.frames[i].pose], subject.frames[i].camera, p)
                            for i, p in zip(chosen, probabilities)]
                started = time.perf_counter()
                scores, weights_seen = vertex_class_scores(subject.faces, views_in, renderer, config)
                labels = label_vertices(scores, weights_seen, subject.vertices, subject.faces, config)
                classify_ms = 1e3 * (time.perf_counter() - started)
                held_out = [i for i in range(len(subject.frames)) if i not in chosen]
                confusions = projected_confusions(renderer, subject, labels)
                total = totals[(source, count, cleanup, mirror)]
                total[0] += confusions.sum(axis=0)
                total[1] += confusions[held_out].sum(axis=0)
                total[2] += segment_ms / subjects
                total[3] += classify_ms / subjects
    rows = [Row(*setting, segmentation_scores(total[0]), segmentation_scores(total[1]), total[2], total[3])
            for setting, total in totals.items()]
    network_scores = segmentation_scores(network_confusion) | {"ms_per_image": per_image_ms}
    return rows, network_scores, outfits


def _percent(scores: str, key: str):
    return lambda row: f"{100 * getattr(row, scores)[key]:.1f}%"


ROW_COLUMNS = [Column("label maps", "source", width=13, align="<"), Column("K", "keyframes", "d", 2),
               Column("cleanup", lambda row: "yes" if row.cleanup else "no", width=7),
               Column("mirror", lambda row: "yes" if row.mirror else "no", width=6),
               Column("mIoU all", _percent("all_scores", "miou"), width=8),
               Column("mAcc all", _percent("all_scores", "macc"), width=8),
               Column("mIoU held", _percent("held_out_scores", "miou"), width=9),
               Column("mAcc held", _percent("held_out_scores", "macc"), width=9),
               Column("segment ms", "segment_ms", ".0f", 10), Column("classify ms", "classify_ms", ".0f", 11)]


def plot_rows(rows: list[Row], path: Path) -> Path:
    with saved_figure(path, 1, 2, dpi=110, figsize=(11, 4.2)) as (figure, (accuracy_axis, time_axis)):
        for source, colour in (("network", "C0"), ("ground truth", "C2")):
            chosen = [row for row in rows if row.source == source and row.cleanup and not row.mirror]
            counts = [row.keyframes for row in chosen]
            accuracy_axis.plot(counts, [100 * row.all_scores["miou"] for row in chosen], "o-", color=colour,
                               label=f"{source} maps: mIoU")
            accuracy_axis.plot(counts, [100 * row.all_scores["macc"] for row in chosen], "s--", color=colour,
                               label=f"{source} maps: mAcc")
            if source == "network":
                time_axis.plot(counts, [row.segment_ms + row.classify_ms for row in chosen], "o-", color=colour,
                               label="segment + classify")
                time_axis.plot(counts, [row.classify_ms for row in chosen], "s--", color="C1", label="classify (Eq. 8)")
        accuracy_axis.axhline(81, color="0.5", linestyle=":", label="goal mIoU 81 %")
        accuracy_axis.axhline(87, color="0.7", linestyle=":", label="goal mAcc 87 %")
        accuracy_axis.set_xlabel("keyframes")
        accuracy_axis.set_ylabel("% (labels projected into all frames)")
        accuracy_axis.legend(fontsize=8)
        time_axis.set_xlabel("keyframes")
        time_axis.set_ylabel("ms per subject")
        time_axis.legend(fontsize=8)
        figure.suptitle("garment labels from keyframes (Table V analogue)")
    return path


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cha bench cloth --part segmentation", description=__doc__.split("\n\n")[0])
    parser.add_argument("--subjects", type=int, default=4, help="held-out synthetic subjects")
    parser.add_argument("--poses", type=int, default=2, help="clip poses besides the A-pose")
    parser.add_argument("--views", type=int, default=8, help="orbit cameras per pose")
    parser.add_argument("--resolution", type=int, default=256, help="image side, px")
    parser.add_argument("--keyframes", default="1,3,5,8", help="comma-separated keyframe counts")
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS, help="segmentation checkpoint")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--quick", action="store_true", help="1 subject, 1 clip pose, 6 views at 128 px")
    parser.add_argument("--out", type=Path, default=Path("out/bench"))
    parser.add_argument("--no-progress", action="store_true")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    import torch

    torch.set_num_threads(max(1, args.threads))
    if args.quick:
        args.subjects, args.poses, args.views, args.resolution = 1, 1, 6, 128
    counts = tuple(sorted({int(value) for value in args.keyframes.split(",")}))
    if not counts or counts[0] < 1 or counts[-1] > (args.poses + 1) * args.views:
        raise ValueError(f"keyframe counts must lie in [1, {(args.poses + 1) * args.views}], got {counts}")
    rows, network, outfits = run_bench(args.subjects, args.poses, args.views, args.resolution, counts,
                                       args.weights, progress=not args.no_progress)
    frames = (args.poses + 1) * args.views
    print(f"{args.subjects} held-out subjects ({', '.join(outfits)}), {frames} frames each "
          f"({args.poses + 1} poses x {args.views} views, {args.resolution}²); mIoU / mAcc over foreground classes")
    print(format_table(ROW_COLUMNS, rows, rule=False))
    print(f"2D network alone (every frame, full image): mIoU {100 * network['miou']:.1f} %, "
          f"mAcc {100 * network['macc']:.1f} %, {network['ms_per_image']:.0f} ms per image")
    print("per class IoU  " + "  ".join(f"{name} {100 * value:.0f}" for name, value in
                                        zip(SEMANTIC_CLASSES[1:], network["iou"][1:]) if value == value))
    plot = plot_rows(rows, args.out / "cloth_segmentation.png")
    print(f"plot: {plot}")
    return 0
