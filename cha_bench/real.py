"""`cha bench real`: the posed avatar over real video (silhouette and garment IoU), and shape error.

Real clip (../shared/data/real_video, green screen; skipped with a message when absent): the
person mask by chroma key and the top / bottom garment masks by colour clustering
(cha_core.metrics.masks) are the references. Every frame runs MediaPipe (video mode, person
segmentation on) and the keypoint fit with the assumed field of view (the clip has no
CameraInfo); the avatar (body + template garments of --outfit, skinned to the body) is posed by
the fit and rasterised with that camera by cha_core.render. Per frame: IoU of the avatar's
silhouette vs the person mask, and of each garment's visible pixels vs its colour mask.
Rows:
- mean body: today's pipeline (the mean anny body, MediaPipe keypoint fit);
- estimated shape: cha_core.hps.shape over --keyframes evenly spaced frames (MediaPipe's
  landmarks and person masks, never the chroma key), then the keypoint fit of the new body;
- + refine: each frame's fit refined against MediaPipe's person mask (cha_core.hps.refine).
Writes out/bench/real/overlays.png (avatar coloured by part over the frames, one row per
method) and iou.png (IoU per frame).

Synthetic subjects (--subjects, anny phenotypes drawn by cha_core.data.subjects, top + bottom
outfits): a turn-around of --keyframes renders (known K), MediaPipe + fit + shape estimate;
shape error = mean vertex distance of the estimated canonical body (the same A-pose, pelvis at
the origin) to the true one, in mm, also after the best single scale (the size a monocular
camera cannot see), against the mean body.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cha_core.plotting import saved_figure
from cha_core.hps.mediapipe_backend import DEFAULT_VERTICAL_FOV_DEG
from cha_core.hps.shape import ShapeConfig

DEFAULT_VIDEO = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real_video" / "female-3-casual.mp4"
PART_COLOURS = {"skin": (240, 170, 60), "hair": (240, 170, 60), "shoes": (240, 170, 60),
                "upper_garment": (230, 40, 40), "lower_garment": (40, 90, 240), "dress": (160, 40, 200)}
"""Overlay colour of each rendered class (RGB)."""


def read_video(path: Path) -> list[np.ndarray]:
    """Every frame of a video file as (H, W, 3) uint8 RGB."""
    import cv2

    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(np.ascontiguousarray(frame[:, :, ::-1]))
    capture.release()
    if not frames:
        raise ValueError(f"no frames could be read from {path}")
    return frames


class RecordedDetector:
    """Replays MediaPipe detections frame by frame (the same detections for every method's fit)."""

    def __init__(self, detections: list):
        self.detections = detections
        self.position = 0

    def detect(self, image: np.ndarray):
        detection = self.detections[self.position % len(self.detections)]
        self.position += 1
        return detection

    def close(self) -> None:
        self.position = 0


def clothed(body_avatar, outfit: tuple[str, ...]):
    """The body avatar wearing the template garments of `outfit` (innermost first), skinned to it."""
    from cha_core.data.subjects import GARMENT_CLASS
    from cha_core.garments import GarmentBody, GarmentSize, make_garment
    from cha_core.render import CLASS_IDS

    body = GarmentBody.from_avatar(body_avatar)
    garments = []
    for garment_type in outfit:
        garments.append(make_garment(garment_type, body, GarmentSize(), inner=list(garments),
                                     name=f"{garment_type}-{len(garments)}"))
    avatar = body_avatar
    avatar.garments = garments
    avatar.validate()
    return avatar, [CLASS_IDS[GARMENT_CLASS[garment_type]] for garment_type in outfit]


@dataclass
class MethodRun:
    """One method over the clip: per-frame IoUs (NaN where nothing was detected) and overlays."""

    name: str
    silhouette: list[float] = field(default_factory=list)
    top: list[float] = field(default_factory=list)
    bottom: list[float] = field(default_factory=list)
    labels: dict[int, np.ndarray] = field(default_factory=dict)
    fit_ms: list[float] = field(default_factory=list)
    build_s: float = 0.0


def render_labels(renderer, avatar, garment_labels: list[int], poser, params, intrinsics: np.ndarray,
                  width: int, height: int) -> np.ndarray:
    """(H, W) uint8 class labels of the posed avatar rasterised with a camera at the optical frame."""
    from cha_core.render import CLASS_IDS, PINHOLE, Camera, Mesh

    body, garments = poser.pose(params)
    camera = Camera(width, height, np.eye(3), np.zeros(3), PINHOLE, intrinsics=np.asarray(intrinsics, np.float64))
    meshes = [Mesh(body, avatar.body.faces, labels=CLASS_IDS["skin"])]
    meshes += [Mesh(vertices, garment.mesh.faces, labels=label, two_sided=True)
               for vertices, garment, label in zip(garments, avatar.garments, garment_labels)]
    return renderer.render(meshes, camera, channels=("labels",)).labels


def score_method(run: MethodRun, renderer, avatar, garment_labels, fits, references, frames) -> None:
    """Fill run's IoUs and labels from per-frame fits (HpsFrame or None) against the references."""
    from cha_core.drive.poser import AvatarPoser
    from cha_core.metrics.masks import mask_iou
    from cha_core.render import CLASS_IDS

    poser = AvatarPoser(avatar)
    height, width = frames[0].shape[:2]
    for index, (fit, (person, top, bottom)) in enumerate(zip(fits, references)):
        if fit is None:
            run.silhouette.append(np.nan), run.top.append(np.nan), run.bottom.append(np.nan)
            continue
        labels = render_labels(renderer, avatar, garment_labels, poser, fit.estimate.params, fit.intrinsics_used,
                               width, height)
        run.labels[index] = labels
        run.fit_ms.append(fit.fit_ms)
        run.silhouette.append(mask_iou(labels > 0, person))
        run.top.append(mask_iou(labels == CLASS_IDS["upper_garment"], top))
        run.bottom.append(mask_iou(labels == CLASS_IDS["lower_garment"], bottom))


def fit_clip(hps, frames: list[np.ndarray]) -> list:
    """The HPS backend's HpsFrame (or None) for every frame, as one video."""
    hps.reset()
    return [hps.estimate(frame) for frame in frames]


def shape_keyframes(fits: list, count: int) -> list:
    """ShapeKeyframes of `count` evenly spaced detected frames (MediaPipe masks, the fit's camera)."""
    from cha_core.hps.shape import ShapeKeyframe

    detected = [fit for fit in fits if fit is not None and fit.detection.mask is not None]
    if not detected:
        raise ValueError("no frame has a detection with a person mask")
    picks = np.unique(np.linspace(0, len(detected) - 1, min(count, len(detected))).round().astype(int))
    return [ShapeKeyframe(detected[i].estimate.params, detected[i].detection.image, detected[i].detection.world,
                          detected[i].detection.visibility, detected[i].detection.mask, detected[i].intrinsics_used)
            for i in picks]


def estimated_body(anny, estimate, avatar_id: str):
    """The body avatar of a ShapeEstimate (phenotype, then scaled)."""
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.hps.shape import scale_avatar

    return scale_avatar(make_body_avatar(estimate.phenotype, avatar_id, anny), estimate.scale)


def overlay(frame: np.ndarray, labels: np.ndarray | None, person: np.ndarray) -> np.ndarray:
    """The frame with the rendered parts blended in colour and the reference silhouette's outline in white."""
    from scipy import ndimage

    from cha_core.render import SEMANTIC_CLASSES

    image = frame.astype(np.float32)
    if labels is not None:
        for class_id, name in enumerate(SEMANTIC_CLASSES):
            if name in PART_COLOURS:
                where = labels == class_id
                image[where] = 0.45 * image[where] + 0.55 * np.array(PART_COLOURS[name], np.float32)
    outline = person & ~ndimage.binary_erosion(person, iterations=1)
    image[outline] = 255.0
    return image.clip(0, 255).astype(np.uint8)


def summarise(values: list[float]) -> tuple[float, float]:
    finite = np.asarray([v for v in values if np.isfinite(v)])
    return (float(finite.mean()), float(finite.min())) if len(finite) else (np.nan, np.nan)


def run_real(args, anny) -> int:
    from tqdm import tqdm

    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.hps.fitting import keypoint_model_from_avatar
    from cha_core.hps.mediapipe_backend import HpsConfig, MediaPipeHps, MediaPipePose
    from cha_core.hps.refine import SilhouetteRefiner
    from cha_core.hps.shape import ShapeEstimator
    from cha_core.metrics.masks import chroma_key_mask, garment_masks
    from cha_core.render import Renderer

    if not args.video.is_file():
        print(f"{args.video} is absent (../shared/data/real_video, see ../shared/data/README.md): "
              "no real-video rows")
        return 0
    out = args.out / "real"
    out.mkdir(parents=True, exist_ok=True)
    frames = read_video(args.video)
    height, width = frames[0].shape[:2]
    print(f"{args.video.name}: {len(frames)} frames {width}x{height}; no CameraInfo: assumed vertical FOV "
          f"{args.fov:.0f} deg; outfit {', '.join(args.outfit)} (template garments)")
    references = []
    for frame in tqdm(frames, desc="reference masks"):
        person = chroma_key_mask(frame)
        references.append((person, *garment_masks(frame, person)))
    start = time.perf_counter()
    with MediaPipePose(args.model, segmentation=True) as detector:
        detections = [detector.detect(frame) for frame in tqdm(frames, desc="MediaPipe")]
    detect_ms = 1000.0 * (time.perf_counter() - start) / len(frames)
    config = HpsConfig(model=args.model, assumed_vertical_fov_deg=args.fov, segmentation=True)
    renderer = Renderer()
    runs = []

    bodies = {"mean body": lambda: make_body_avatar(None, "real-mean", anny)}
    estimate = None
    mean_fits = None
    for name in ("mean body", "mean body + refine", "estimated shape", "estimated shape + refine"):
        start = time.perf_counter()
        if name == "estimated shape":
            estimator = ShapeEstimator(anny, shape_config(args))
            estimate = estimator.estimate(shape_keyframes(mean_fits, args.keyframes))
            print(f"estimated shape in {estimate.seconds:.1f} s from {args.keyframes} keyframes: "
                  + ", ".join(f"{key} {value:.2f}" for key, value in estimate.phenotype.items())
                  + f", scale {estimate.scale:.3f}; silhouette inside {estimate.inside_px.mean():.1f} px, "
                    f"coverage {estimate.coverage_px.mean():.1f} px")
            bodies["estimated shape"] = lambda estimate=estimate: estimated_body(anny, estimate, "real-shape")
        refine = name.endswith("+ refine")
        body_avatar = bodies[name.removesuffix(" + refine")]()
        keypoint_model, tpose_vertices = keypoint_model_from_avatar(body_avatar)
        refiner = SilhouetteRefiner(body_avatar, keypoint_model, tpose_vertices) if refine else None
        avatar, garment_labels = clothed(body_avatar, tuple(args.outfit))
        run = MethodRun(name, build_s=time.perf_counter() - start)
        hps = MediaPipeHps(replace(config, refine_silhouette=refine), keypoint_model, RecordedDetector(detections),
                           refiner)
        fits = fit_clip(hps, frames)
        if name == "mean body":
            mean_fits = fits
        score_method(run, renderer, avatar, garment_labels, fits, references, frames)
        runs.append(run)
    renderer.release()

    detected = sum(detection is not None for detection in detections)
    print(f"\nreal clip {args.video.name}: {detected}/{len(frames)} frames detected; IoU vs chroma-key person mask "
          f"and colour-clustered garments")
    print(f"{'method':<26} {'sil mean':>8} {'sil worst':>9} {'top mean':>8} {'top worst':>9} {'bottom mean':>11} "
          f"{'bottom worst':>12} {'fit ms':>7} {'build s':>8}")
    for run in runs:
        (sil, sil_worst), (top, top_worst), (bottom, bottom_worst) = map(summarise, (run.silhouette, run.top, run.bottom))
        print(f"{run.name:<26} {sil:>8.3f} {sil_worst:>9.3f} {top:>8.3f} {top_worst:>9.3f} {bottom:>11.3f} "
              f"{bottom_worst:>12.3f} {np.median(run.fit_ms):>7.1f} {run.build_s:>8.1f}")
    print(f"MediaPipe detection (pose + segmentation): {detect_ms:.0f} ms/frame; build s = body + garments + "
          "keypoint model (+ shape estimate)")

    columns = np.unique(np.linspace(0, len(frames) - 1, args.sheet_frames).round().astype(int))
    person_rows, person_cols = np.nonzero(np.any([references[i][0] for i in columns], axis=0))
    crop_top, crop_bottom = max(person_rows.min() - 16, 0), min(person_rows.max() + 16, height)
    crop_left, crop_right = max(person_cols.min() - 16, 0), min(person_cols.max() + 16, width)
    sheet = np.concatenate([np.concatenate([overlay(frames[i], run.labels.get(i), references[i][0])[crop_top:crop_bottom,
                                                                                           crop_left:crop_right]
                                            for i in columns], 1) for run in runs], 0)
    tile_height, tile_width = crop_bottom - crop_top, crop_right - crop_left
    with saved_figure(out / "overlays.png", figsize=(sheet.shape[1] / 100 + 1.5, sheet.shape[0] / 100 + 0.6)) \
            as (_, axis):
        axis.imshow(sheet)
        axis.set_yticks([(row + 0.5) * tile_height for row in range(len(runs))], [run.name for run in runs])
        axis.set_xticks([(col + 0.5) * tile_width for col in range(len(columns))], [f"frame {i}" for i in columns])
        axis.set_title("avatar by part (orange body, red top, blue bottom) over the frame; white: chroma-key outline")
    with saved_figure(out / "iou.png", figsize=(8, 3.5)) as (_, axis):
        for run in runs:
            axis.plot(run.silhouette, label=f"{run.name}: silhouette")
            axis.plot(run.top, "--", label=f"{run.name}: top")
        axis.set_xlabel("frame")
        axis.set_ylabel("IoU")
        axis.grid(alpha=0.3)
        axis.legend(fontsize=7)
    print(f"wrote {out / 'overlays.png'} and {out / 'iou.png'}")
    return 0


def run_synthetic(args, anny) -> None:
    from tqdm import tqdm

    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.data.subjects import SubjectConfig, a_pose_params, make_subject
    from cha_core.drive.poser import AvatarPoser
    from cha_core.hps.fitting import keypoint_model_from_avatar
    from cha_core.hps.mediapipe_backend import HpsConfig, MediaPipeHps
    from cha_core.hps.shape import ShapeEstimator, ShapeKeyframe
    from cha_core.render import Renderer, orbit_camera

    renderer = Renderer()
    mean = make_body_avatar(None, "synthetic-mean", anny)
    hps = MediaPipeHps(HpsConfig(model=args.model, static_image_mode=True, segmentation=True),
                       keypoint_model_from_avatar(mean)[0])
    estimator = ShapeEstimator(anny, shape_config(args))
    rows = []
    for seed in tqdm(range(args.subjects), desc="synthetic subjects"):
        subject = make_subject(seed, anny=anny, config=SubjectConfig(dress_probability=0.0))
        body, garments = AvatarPoser(subject.avatar).pose(a_pose_params())
        keyframes = []
        for yaw in np.linspace(0.0, 2.0 * np.pi, args.keyframes, endpoint=False):
            camera = orbit_camera(np.array([0.0, -0.1, 0.0]), yaw, 3.0, 512, 512)
            image = renderer.render(subject.scene([body, *garments]), camera, subject.appearance, channels=("rgb",)).rgb
            fit = hps.estimate(image, intrinsics=camera.intrinsics)
            if fit is not None:
                keyframes.append(ShapeKeyframe(fit.estimate.params, fit.detection.image, fit.detection.world,
                                               fit.detection.visibility, fit.detection.mask, camera.intrinsics))
        if not keyframes:
            rows.append((seed, subject, None, 0))
            continue
        estimate = estimator.estimate(keyframes)
        rows.append((seed, subject, estimate, len(keyframes)))
    renderer.release()
    print(f"\nsynthetic shape error ({args.subjects} subjects, {args.keyframes}-view turn-around renders at 3 m, known K; "
          "mean vertex distance in the canonical A-pose, mm)")
    print(f"{'seed':>4} {'outfit':<20} {'height m':>8} {'mean body':>9} {'estimated':>9} {'est, best scale':>15} "
          f"{'scale':>6} {'s':>5}")
    truth_errors = {"mean": [], "estimated": [], "scaled": []}
    mean_vertices = mean.body.vertices.astype(np.float64)
    for seed, subject, estimate, count in rows:
        true = subject.avatar.body.vertices.astype(np.float64)
        height = float(np.ptp(true[:, 1]))
        error = lambda vertices, true=true: 1000.0 * float(np.linalg.norm(vertices - true, axis=1).mean())
        outfit = "+".join(subject.meta["outfit"])
        if estimate is None:
            print(f"{seed:>4} {outfit:<20} {height:>8.2f} {error(mean_vertices):>9.1f} {'no detection':>9}")
            continue
        got = estimated_body(anny, estimate, "synthetic-estimate").body.vertices.astype(np.float64)
        best = float((got * true).sum() / max((got * got).sum(), 1e-12))
        truth_errors["mean"].append(error(mean_vertices))
        truth_errors["estimated"].append(error(got))
        truth_errors["scaled"].append(error(best * got))
        print(f"{seed:>4} {outfit:<20} {height:>8.2f} {error(mean_vertices):>9.1f} {error(got):>9.1f} "
              f"{error(best * got):>15.1f} {estimate.scale:>6.3f} {estimate.seconds:>5.1f}")
    if truth_errors["mean"]:
        print(f"{'mean':>4} {'':<20} {'':>8} {np.mean(truth_errors['mean']):>9.1f} "
              f"{np.mean(truth_errors['estimated']):>9.1f} {np.mean(truth_errors['scaled']):>15.1f}")
        print("s = shape-estimate seconds; 'best scale' removes the one size factor a monocular camera cannot observe")


def shape_config(args) -> ShapeConfig:
    return ShapeConfig(assumed_vertical_fov_deg=args.fov, coverage_sigma_px=args.coverage_sigma_px,
                       scale_sigma=args.scale_sigma)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench real", description=__doc__.splitlines()[0])
    parser.add_argument("--video", type=Path, default=DEFAULT_VIDEO, help="green-screen video file")
    parser.add_argument("--outfit", nargs="+", default=["pants", "longsleeve"],
                        help="garment types worn, innermost first (template garments on the body)")
    parser.add_argument("--fov", type=float, default=DEFAULT_VERTICAL_FOV_DEG, help="assumed vertical field of view, degrees")
    parser.add_argument("--keyframes", type=int, default=8, help="keyframes of the shape estimate")
    parser.add_argument("--subjects", type=int, default=8, help="synthetic subjects for the shape error (0: none)")
    parser.add_argument("--sheet-frames", type=int, default=8, help="frames in the contact sheet")
    parser.add_argument("--model", default="full", choices=("lite", "full", "heavy"), help="MediaPipe pose model")
    parser.add_argument("--coverage-sigma-px", type=float, default=ShapeConfig.coverage_sigma_px,
                        help="shape estimate: mask coverage tolerance, pixels (clothes widen the mask)")
    parser.add_argument("--scale-sigma", type=float, default=ShapeConfig.scale_sigma,
                        help="shape estimate: log-size tolerance against MediaPipe's metric limb lengths")
    parser.add_argument("--skip-real", action="store_true", help="only the synthetic shape error")
    parser.add_argument("--out", type=Path, default=Path("out/bench"), help="output directory")
    args = parser.parse_args(argv)
    if args.keyframes < 1 or args.subjects < 0 or args.sheet_frames < 1:
        parser.error("--keyframes and --sheet-frames must be >= 1, --subjects >= 0")
    from cha_core.body.anny_backend import AnnyBody

    anny = AnnyBody()
    status = 0 if args.skip_real else run_real(args, anny)
    if args.subjects:
        run_synthetic(args, anny)
    return status


if __name__ == "__main__":
    sys.exit(main())
