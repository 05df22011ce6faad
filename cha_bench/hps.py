"""`python -m cha_bench.hps` (`cha bench hps`): the MediaPipe HPS backend on rendered frames.

Frames: the default anny body (skin only, no garments) posed by real motion clips, rendered by
cha_core.render with a seeded AppearanceSampler from an orbit camera at several yaws (pinhole,
512x512, 40° vertical FOV, 3 m), ground truth = the SMPL-X joints and the body's yaw in the
camera frame. Each (clip, yaw) sequence runs as video (tracking, warm-started fits between
keyframes). Reported: detection rate; MPJPE in mm of the fitted joints (pelvis-aligned, and
after Procrustes) and of the raw landmark->SMPL-X mapping; PCK@50 mm (after Procrustes);
yaw error; ms/frame of detection, full fits and warm fits; and what predicting the images between
detections costs (cha_core.hps.predict: joint error of predicted frames on the clips' true
parameters, detections at 15 and 10 Hz). Writes out/bench/hps.png (errors
per yaw, one rendered frame with the fit overlaid) and out/bench/hps_messi.png (the fitted
body on opencv-doc's messi5.jpg) plus hps_astronaut.png (skimage.data.astronaut()).
"""
from __future__ import annotations

import argparse
import functools
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from cha_bench.common import Column, format_table, saved_figure
from cha_core.body.smplx_layout import SmplxParams
from cha_core.hps.fitting import landmarks_to_smplx, mpjpe_mm
from cha_core.metrics.alignment import similarity_align
from cha_core.selection.yaw import wrap_angle, yaw_from_global_orient

MESSI = Path("/usr/share/doc/opencv-doc/examples/data/messi5.jpg")
DEFAULT_CLIPS = ("deepmimic_walk", "deepmimic_dance_a", "deepmimic_punch")
DEFAULT_YAWS_DEG = (0.0, 45.0, 90.0, 135.0, 180.0, -90.0)
BODY_CENTRE = np.array([0.0, -0.1, 0.0])
"""Orbit target (canonical frame, pelvis at the origin): a little below the pelvis."""


def skeleton_joints(skeleton, params: SmplxParams) -> np.ndarray:
    """(22, 3) SMPL-X body joints of the skeleton driven by params (with its translation), m."""
    import torch

    from cha_core.body.smplx_adapter import smplx_joint_positions

    def tensor(value):
        return torch.as_tensor(np.asarray(value, np.float64))[None]

    return smplx_joint_positions(skeleton, tensor(params.global_orient), tensor(params.body_pose),
                                 transl=tensor(params.transl))[0].numpy()


@dataclass
class RenderedFrame:
    """A rendered frame with ground truth in the camera optical frame: joints (22, 3), yaw (rad)."""

    image: np.ndarray
    joints: np.ndarray
    yaw: float
    intrinsics: np.ndarray


class BodyScene:
    """Renders the default anny body posed by SMPL-X parameters (skin only)."""

    def __init__(self, seed: int = 0):
        from cha_core.avatar.body_avatar import make_body_avatar
        from cha_core.drive.poser import AvatarPoser
        from cha_core.render import AppearanceSampler, Renderer

        self.avatar = make_body_avatar(None, "hps-eval")
        self.poser = AvatarPoser(self.avatar)
        self.renderer = Renderer()
        self.sampler = AppearanceSampler(seed)

    def close(self) -> None:
        self.renderer.release()

    def render(self, params: SmplxParams, yaw: float, size: int = 512, distance: float = 3.0) -> RenderedFrame:
        from cha_core.render import Mesh, orbit_camera

        body, _ = self.poser.pose(params)
        camera = orbit_camera(BODY_CENTRE + params.transl, yaw, distance, size, size)
        output = self.renderer.render([Mesh(body, self.avatar.body.faces, two_sided=False)], camera,
                                      self.sampler.sample(), channels=("rgb",))
        joints = skeleton_joints(self.avatar.skeleton, params)
        rotation = camera.rotation @ Rotation.from_rotvec(params.global_orient).as_matrix()
        yaw_camera = yaw_from_global_orient(Rotation.from_matrix(rotation).as_rotvec(), "camera")
        return RenderedFrame(output.rgb, camera.to_camera(joints), yaw_camera, np.asarray(camera.intrinsics))


def pck(points: np.ndarray, reference: np.ndarray, threshold_mm: float = 50.0) -> float:
    """Fraction of joints within threshold after Procrustes alignment."""
    aligned = similarity_align(points, reference)
    return float(np.mean(1000.0 * np.linalg.norm(aligned - reference, axis=1) < threshold_mm))


@functools.lru_cache(maxsize=1)
def overlay_poser():
    """Poser of the default body (the body the fit publishes), built once for all overlays."""
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.drive.poser import AvatarPoser

    return AvatarPoser(make_body_avatar(None, "hps-overlay"))


def posed_mesh_pixels(backend, frame) -> tuple[np.ndarray, np.ndarray]:
    """(V, 2) pixels of the fitted default body's mesh and its faces, for overlays."""
    from cha_core.hps.mediapipe_backend import project

    poser = overlay_poser()
    vertices, _ = poser.pose(frame.estimate.params)
    return project(np.asarray(vertices, np.float64), frame.intrinsics_used), poser.avatar.body.faces


def draw_overlay(axis, image: np.ndarray, backend, frame, title: str) -> None:
    """Image with the fitted body's projected mesh (wireframe) and fitted/detected landmarks."""
    from matplotlib.collections import PolyCollection

    axis.imshow(image)
    if frame is not None:
        pixels, faces = posed_mesh_pixels(backend, frame)
        triangles = pixels[faces[::4]]
        triangles = triangles[np.all(np.isfinite(triangles), axis=(1, 2))]
        axis.add_collection(PolyCollection(triangles, facecolors=(0.1, 0.6, 1.0, 0.08),
                                           edgecolors=(0.1, 0.5, 1.0, 0.25), linewidths=0.2))
        axis.plot(frame.projected[:, 0], frame.projected[:, 1], "o", ms=3, color="yellow", label="fitted")
        axis.plot(frame.detection.image[:, 0], frame.detection.image[:, 1], "+", ms=4, color="red",
                  label="MediaPipe")
        axis.legend(loc="lower right", fontsize=6)
    axis.set_title(title, fontsize=8)
    axis.set_xlim(0, image.shape[1])
    axis.set_ylim(image.shape[0], 0)
    axis.axis("off")


YAW_COLUMNS = [Column("yaw", "yaw", width=6), Column("det", "det", width=5), Column("MPJPE", "mpjpe", ".1f", 7),
               Column("PA-MPJPE", "pa_mpjpe", ".1f", 9), Column("map MPJPE", "mapped_mpjpe", ".1f", 10),
               Column("map PA", "mapped_pa", ".1f", 7), Column("PCK50", "pck", ".2f", 6),
               Column("yaw err", lambda row: None if row["yaw_error"] is None else f"{row['yaw_error']:.1f}°", width=8),
               Column("transl", "transl_error", ".0f", 7)]


def yaw_summary(label: str, found: list[dict], detected: str) -> dict:
    """One YAW_COLUMNS row: means over the frames where a person was found (median |yaw error|)."""
    if not found:
        return {"yaw": label, "det": "0", "yaw_error": None}
    return {"yaw": label, "det": detected, "yaw_error": float(np.median([row["yaw_error"] for row in found])),
            **{key: float(np.mean([row[key] for row in found]))
               for key in ("mpjpe", "pa_mpjpe", "mapped_mpjpe", "mapped_pa", "pck", "transl_error")}}


def run_photo(backend, image: np.ndarray, path: Path, title: str):
    """Fit one photo (static image mode semantics: a fresh full fit) and save the overlay PNG."""
    backend.reset()
    frame = backend.estimate(image)
    label = "no person detected" if frame is None else (
        f"{title}: fit rms {frame.fit.rms_mm:.0f} mm, detect {frame.detect_ms:.0f} ms, fit {frame.fit_ms:.1f} ms")
    with saved_figure(path, dpi=130, figsize=(7, 7 * image.shape[0] / image.shape[1])) as (_, axis):
        draw_overlay(axis, image, backend, frame, label)
    return frame


PREDICT_EVERY = (2, 3)
"""Detect every k-th image of a 30 Hz camera (15 and 10 Hz detections) in the prediction table."""


def prediction_rows(clip_names: list[str], skeleton) -> list[dict]:
    """What predicting between detections costs (cha_core.hps.predict), on the clips' true parameters:
    detections every k-th frame (perfect ones, so only the prediction's own error counts), the frames
    between predicted from the last two; joint error (mm, with the root motion) of the predicted frames."""
    from cha_core.hps import BodyEstimate
    from cha_core.hps.predict import BodyPredictor
    from cha_core.motion.library import OUTPUT_FPS, load_clip

    rows = []
    for name in clip_names:
        clip = load_clip(name)
        truth = [clip.params(index) for index in range(clip.frame_count)]
        true_joints = [skeleton_joints(skeleton, params) for params in truth]
        for every in PREDICT_EVERY:
            predictor, errors = BodyPredictor(), []
            for index, params in enumerate(truth):
                stamp = index / OUTPUT_FPS
                if index % every == 0:
                    predictor.add(stamp, BodyEstimate(params=params))
                elif index > every:
                    predicted = predictor.predict(stamp).params
                    errors.append(1000.0 * np.linalg.norm(skeleton_joints(skeleton, predicted) - true_joints[index],
                                                         axis=1).mean())
            rows.append({"clip": name, "rate": f"{OUTPUT_FPS / every:.0f} Hz", "frames": len(errors),
                         "mean": float(np.mean(errors)), "p95": float(np.percentile(errors, 95)),
                         "max": float(np.max(errors))})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cha bench hps", description=__doc__.splitlines()[0])
    parser.add_argument("--clips", nargs="+", default=list(DEFAULT_CLIPS), help="motion clips (cha motion list)")
    parser.add_argument("--yaws", nargs="+", type=float, default=list(DEFAULT_YAWS_DEG), help="camera yaws, degrees")
    parser.add_argument("--frames", type=int, default=12, help="frames per (clip, yaw) sequence")
    parser.add_argument("--stride", type=int, default=2, help="clip frames between rendered frames")
    parser.add_argument("--model", default="full", choices=("lite", "full", "heavy"), help="MediaPipe pose model")
    parser.add_argument("--out", type=Path, default=Path("out/bench"), help="output directory")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.stride < 1:
        parser.error("--frames and --stride must be >= 1")

    from tqdm import tqdm

    from cha_core.motion.library import load_clip
    from cha_core.hps.mediapipe_backend import HpsConfig, MediaPipeHps

    args.out.mkdir(parents=True, exist_ok=True)
    scene = BodyScene()
    backend = MediaPipeHps(HpsConfig(model=args.model))
    rows = []
    example = None
    sequences = [(clip, yaw) for clip in args.clips for yaw in args.yaws]
    clips = {name: load_clip(name) for name in args.clips}
    for clip_name, yaw_deg in tqdm(sequences, desc="hps bench"):
        clip = clips[clip_name]
        backend.reset()
        for step in range(args.frames):
            index = (step * args.stride) % clip.frame_count
            params = clip.params(index)
            params.transl = np.zeros(3, np.float32)
            rendered = scene.render(params, np.deg2rad(yaw_deg))
            frame = backend.estimate(rendered.image, intrinsics=rendered.intrinsics)
            row = {"clip": clip_name, "yaw": yaw_deg, "detected": frame is not None}
            if frame is not None:
                fitted = frame.fit.joints
                mapped, _ = landmarks_to_smplx(frame.detection.world, frame.detection.visibility,
                                               backend.keypoint_model)
                reference = rendered.joints
                yaw_fit = yaw_from_global_orient(frame.estimate.params.global_orient, "camera")
                row.update(mpjpe=mpjpe_mm(fitted, reference), pa_mpjpe=mpjpe_mm(fitted, reference, True),
                           mapped_mpjpe=mpjpe_mm(mapped * frame.fit.scale, reference),
                           mapped_pa=mpjpe_mm(mapped, reference, True), pck=pck(fitted, reference),
                           yaw_error=abs(np.rad2deg(wrap_angle(yaw_fit - rendered.yaw))),
                           detect_ms=frame.detect_ms, fit_ms=frame.fit_ms, full=frame.full_fit,
                           transl_error=1000.0 * float(np.linalg.norm(frame.estimate.params.transl
                                                                      - (reference[0]))))
                if example is None and yaw_deg == 45.0:
                    example = (rendered.image, frame)
            rows.append(row)
    scene.close()

    detected = [row for row in rows if row["detected"]]
    print(f"\nMediaPipe HPS ({args.model}) on {len(rows)} rendered frames "
          f"({len(args.clips)} clips x {len(args.yaws)} yaws x {args.frames}), anny body without garments")
    print(f"detection rate: {len(detected)}/{len(rows)} = {len(detected) / max(len(rows), 1):.0%}")
    per_yaw = {yaw: [row for row in rows if row["yaw"] == yaw and row["detected"]] for yaw in args.yaws}
    summary = [yaw_summary(f"{yaw:.0f}", per_yaw[yaw],
                           f"{len(per_yaw[yaw]):>2}/{sum(row['yaw'] == yaw for row in rows):<2}") for yaw in args.yaws]
    if detected:
        summary.append(yaw_summary("all", detected, str(len(detected))))
    print(format_table(YAW_COLUMNS, summary, rule=False))
    if detected:
        full = [row for row in detected if row["full"]]
        warm = [row for row in detected if not row["full"]]
        print("MPJPE/PA-MPJPE mm (pelvis-aligned / Procrustes); 'map' = landmark->SMPL-X table without fit; "
              "yaw err = median |yaw error|; transl = pelvis position error, mm")
        print(f"ms/frame: detection {np.median([row['detect_ms'] for row in detected]):.1f} (median), "
              f"full fit {np.median([row['fit_ms'] for row in full]) if full else float('nan'):.1f} ({len(full)}), "
              f"warm fit {np.median([row['fit_ms'] for row in warm]) if warm else float('nan'):.1f} ({len(warm)})")

    prediction = prediction_rows(args.clips, scene.avatar.skeleton)
    print("\nprediction between detections (30 Hz camera, detections every 2nd / 3rd frame, true parameters as the "
          "detections): joint error of the predicted frames, mm")
    print(format_table([Column("clip", "clip", width=18, align="<"), Column("detections", "rate", width=10),
                        Column("predicted", "frames", "d", 9), Column("mean", "mean", ".1f", 6),
                        Column("p95", "p95", ".1f", 6), Column("max", "max", ".1f", 6)], prediction, rule=False))

    with saved_figure(args.out / "hps.png", 1, 2, dpi=120, figsize=(11, 4.5)) as (_, axes):
        yaws = [yaw for yaw in args.yaws if per_yaw[yaw]]
        for key, label in (("mpjpe", "MPJPE"), ("pa_mpjpe", "PA-MPJPE"), ("mapped_pa", "landmarks PA")):
            axes[0].plot(yaws, [np.mean([row[key] for row in per_yaw[yaw]]) for yaw in yaws], "o-", label=label)
        axes[0].set_xlabel("camera yaw (deg)")
        axes[0].set_ylabel("mm")
        axes[0].set_title(f"MediaPipe HPS on renders, detection {len(detected)}/{len(rows)}")
        axes[0].legend()
        axes[0].grid(alpha=0.3)
        if example is not None:
            draw_overlay(axes[1], example[0], backend, example[1], "rendered frame, yaw 45°: fitted body")
        else:
            axes[1].axis("off")
    print(f"wrote {args.out / 'hps.png'}")

    photos = []
    if MESSI.is_file():
        import cv2

        photos.append(("messi5.jpg", cv2.cvtColor(cv2.imread(str(MESSI)), cv2.COLOR_BGR2RGB), "hps_messi.png"))
    else:
        print(f"{MESSI} is missing (apt-get install -y opencv-doc): no messi overlay")
    from skimage import data

    photos.append(("skimage astronaut", data.astronaut(), "hps_astronaut.png"))
    for title, image, name in photos:
        frame = run_photo(backend, image, args.out / name, title)
        state = "no person detected" if frame is None else \
            f"fit rms {frame.fit.rms_mm:.0f} mm, detect {frame.detect_ms:.0f} ms, fit {frame.fit_ms:.1f} ms"
        print(f"{title}: {state}; wrote {args.out / name}")
    backend.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
