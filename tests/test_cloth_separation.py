"""The separation and recovery stages end to end on a data-engine subject: garments found, typed,
layered and close to the true garments; inner body closed; rest-state garments remeshed,
smoother and clear of the body. Plus the outfit-exclusion rule and garment typing on every template."""
from dataclasses import replace

import numpy as np
import pytest
import trimesh


from cha_bench.recovery import bunch_wrinkles
from cha_core.separation.classify import CLASS_COUNT, GarmentRegion, exclusive_outfit_scores, one_hot_probabilities
from cha_core.recovery.rest_state import AvatarRecoveryConfig, RecoveryConfig, recover_avatar
from cha_core.separation.separate import Keyframe, SeparationConfig, garment_type_of, separate_clothing
from cha_core.data.frames import orbit_cameras
from cha_core.data.subjects import a_pose_params, make_subject
from cha_core.drive.poser import AvatarPoser
from cha_core.garments import GarmentBody, make_garment
from cha_core.garments.geometry import SurfaceQuery
from cha_core.garments.templates import MIN_CLEARANCE_M
from cha_core.render import CLASS_IDS, Renderer
from helpers import ProgressLog, is_monotone_to_100

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def distances(mesh, points: np.ndarray) -> np.ndarray:
    """(P,) distance of each point to the mesh surface."""
    return SurfaceQuery(mesh.vertices.astype(np.float64), mesh.faces).nearest(np.asarray(points, np.float64))[0]


class LabelMapSegmenter:
    """Stands in for the segmentation network with the renderer's exact label maps (the network
    itself is tested in test_cloth_segmentation.py), in keyframe order."""

    def __init__(self, label_maps):
        self.label_maps = label_maps

    def predict_batch(self, images, boxes):
        assert len(images) == len(boxes) == len(self.label_maps)
        assert all(box is not None for box in boxes)
        return [one_hot_probabilities(labels) for labels in self.label_maps]


@pytest.fixture(scope="module")
def subject():
    return make_subject(5, outfit=("pants", "tshirt"))


@pytest.fixture(scope="module")
def separation_progress():
    return ProgressLog()


@pytest.fixture(scope="module")
def separated(subject, separation_progress):
    """separate_clothing on the subject's merged canonical mesh, seen in the A-pose from 4 orbit views."""
    params = a_pose_params()
    body, garments = AvatarPoser(subject.avatar).pose(params)
    keyframes, label_maps = [], []
    with Renderer() as renderer:
        for camera in orbit_cameras(np.random.default_rng(3), np.concatenate([body, *garments]), 4, 160):
            output = renderer.render(subject.scene([body, *garments]), camera, subject.appearance,
                                     channels=("rgb", "labels"))
            keyframes.append(Keyframe(output.rgb, camera, params))
            label_maps.append(output.labels)
        result = separate_clothing(subject.avatar, subject.canonical_vertices(), subject.merged_faces(), keyframes,
                                   LabelMapSegmenter(label_maps), renderer, progress=separation_progress)
    return result


def test_separation_finds_the_typed_layered_garments(subject, separated):
    garments = separated.avatar.garments
    assert [(g.name, g.garment_type, g.layer, g.material_preset) for g in garments] == [
        ("pants", "pants", 0, "denim"), ("tshirt", "tshirt", 1, "jersey")]
    # Garment vertices only, and the pants only below the T-shirt: what lies within the visibility
    # depth tolerance (1 cm) under another layer takes that layer's label in this merged multi-layer
    # test mesh (a reconstruction has one surface).
    truth = subject.vertex_labels()
    vertices = subject.canonical_vertices()
    upper = truth == CLASS_IDS["upper_garment"]
    lower_uncovered = (truth == CLASS_IDS["lower_garment"]) & (vertices[:, 1] < vertices[upper, 1].min())
    assert (separated.labels[upper] == truth[upper]).mean() > 0.98
    assert (separated.labels[lower_uncovered] == truth[lower_uncovered]).mean() > 0.98
    for garment, true_garment in zip(garments, subject.avatar.garments):
        to_true = distances(true_garment.mesh, garment.mesh.vertices)
        to_found = distances(garment.mesh, true_garment.mesh.vertices)
        assert np.quantile(to_true, 0.9) < 0.005, garment.name   # what was found is that garment
        assert np.mean(to_found < 0.01) > 0.85, garment.name     # and most of it was found
        np.testing.assert_allclose(garment.mesh.skin_weights.sum(axis=1), 1.0, atol=1e-5)
    assert set(separated.seconds) == {"skin", "segment", "classify", "inner_body", "garments"}


def test_separation_reports_its_progress_after_each_step_and_garment(separated, separation_progress):
    assert separation_progress.steps == ["skin", "segment", "classify", "inner_body", "garments"]
    assert is_monotone_to_100(separation_progress.percents)
    garment_reports = [percent for step, percent in separation_progress if step == "garments"]
    assert len(garment_reports) == len(separated.regions) + 1 == 3
    # inner_body (21 % to 88 %): after its oriented points, its Poisson surface and its skin weights
    assert separation_progress.percents[:6] == pytest.approx([13.0, 17.0, 21.0, 33.06, 76.61, 88.0])
    assert garment_reports == pytest.approx([94.0, 100.0, 100.0])


def test_separation_builds_a_closed_skinned_inner_body(subject, separated):
    inner = separated.avatar.body
    mesh = trimesh.Trimesh(inner.vertices, inner.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    np.testing.assert_allclose(inner.skin_weights.sum(axis=1), 1.0, atol=1e-5)
    assert separated.avatar.skeleton is subject.avatar.skeleton


def test_separation_rejects_bad_inputs(subject):
    vertices, faces = subject.canonical_vertices(), subject.merged_faces()
    with pytest.raises(ValueError, match="at least one keyframe"):
        separate_clothing(subject.avatar, vertices, faces, [], LabelMapSegmenter([]))
    camera = orbit_cameras(np.random.default_rng(0), vertices, 1, 32)[0]
    wrong_size = Keyframe(np.zeros((16, 16, 3), np.uint8), camera, a_pose_params())
    with pytest.raises(ValueError, match="like its camera"):
        separate_clothing(subject.avatar, vertices, faces, [wrong_size], LabelMapSegmenter([None]))
    bad = vertices.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        separate_clothing(subject.avatar, bad, faces, [wrong_size], LabelMapSegmenter([None]))


def test_exclusive_outfit_drops_the_minority_outfit():
    scores = np.zeros((10, CLASS_COUNT))
    scores[:4, CLASS_IDS["upper_garment"]] = 1.0
    scores[4:7, CLASS_IDS["lower_garment"]] = 1.0
    scores[7:, CLASS_IDS["dress"]] = 1.0
    scores[7:, CLASS_IDS["upper_garment"]] = 0.4
    separates = exclusive_outfit_scores(scores)
    assert np.all(separates[:, CLASS_IDS["dress"]] == 0) and np.all(separates.argmax(axis=1)[7:] == CLASS_IDS["upper_garment"])
    scores[:7, CLASS_IDS["dress"]] = 2.0   # now the dress wins: lower garment dropped, a top over it kept
    dress = exclusive_outfit_scores(scores)
    assert np.all(dress[:, CLASS_IDS["lower_garment"]] == 0) and dress[:, CLASS_IDS["upper_garment"]].sum() > 0
    no_dress = np.zeros((3, CLASS_COUNT))
    no_dress[:, CLASS_IDS["skin"]] = 1.0
    assert exclusive_outfit_scores(no_dress) is no_dress


@pytest.mark.parametrize("garment_type", ["tshirt", "longsleeve", "tanktop", "pants", "shorts", "skirt"])
def test_garment_type_is_read_from_the_body_parts_covered(subject, garment_type):
    body = GarmentBody.from_avatar(subject.avatar)
    garment = make_garment(garment_type, body)
    class_name = "upper_garment" if garment_type in ("tshirt", "longsleeve", "tanktop") else "lower_garment"
    mesh = trimesh.Trimesh(garment.mesh.vertices, garment.mesh.faces, process=False)
    region = GarmentRegion(CLASS_IDS[class_name], class_name, mesh, np.arange(len(mesh.vertices)),
                           np.arange(len(mesh.faces)), 1)
    assert garment_type_of(region, body, SeparationConfig()) == garment_type


def test_recovery_stage_smooths_remeshes_and_clears_the_body(subject):
    """A separated avatar whose T-shirt carries bunched wrinkles: the stage remeshes both garments
    to the budget, removes most of the wrinkle energy and keeps them clear of the body."""
    avatar = subject.avatar
    tshirt = avatar.garments[1]
    wrinkled = bunch_wrinkles(tshirt.mesh.vertices.astype(np.float64), tshirt.mesh.faces, amplitude=0.004)
    separated = replace(avatar, garments=[avatar.garments[0],
                                          replace(tshirt, mesh=replace(tshirt.mesh, vertices=wrinkled.astype(np.float32)))])
    config = AvatarRecoveryConfig(recovery=RecoveryConfig(max_iterations=25), target_vertex_count=900)
    progress = ProgressLog()
    rested, reports = recover_avatar(separated, config, progress)
    names = [g.name for g in avatar.garments]
    # inner layer first, each garment half of the run; a report per Newton iteration and one at its end
    order = [g.name for g in sorted(avatar.garments, key=lambda g: g.layer)]
    assert progress.steps == [f"{name}: {step}" for name in order for step in ("remesh", "recovery", "push_out")]
    assert is_monotone_to_100(progress.percents)
    assert (f"{order[0]}: push_out", 50.0) in progress
    iterations = {name: sum(step == f"{name}: recovery" for step, _ in progress) for name in order}
    assert iterations == {report.name: report.iterations + 1 for report in reports}
    assert [g.name for g in rested.garments] == names and [r.name for r in reports] == names
    body = GarmentBody.from_avatar(avatar)
    for garment, report in zip(rested.garments, reports):
        assert report.vertices_before > 4000 and 700 <= report.vertices_after <= 900
        assert report.vertices_after == len(garment.mesh.vertices)
        assert report.wrinkle_energy_after < report.wrinkle_energy_before
        distance, *_ = body.query.nearest(garment.mesh.vertices.astype(np.float64))
        assert distance.min() > MIN_CLEARANCE_M - 1e-4, garment.name
        assert np.isfinite(garment.mesh.vertices).all()
        np.testing.assert_allclose(garment.mesh.skin_weights.sum(axis=1), 1.0, atol=1e-5)
    # static friction keeps the cloth where it rests on the body: 7.9 mm mean from the template
    # (the input's folds are 2.9 mm); a frictionless body lets gravity slide it 31.8 mm down
    rested_distance = np.abs(distances(tshirt.mesh, rested.garments[1].mesh.vertices))
    assert rested_distance.mean() < 0.012
    assert rested.body is separated.body and rested.version == separated.version
