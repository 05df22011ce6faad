"""Multi-frame joint classification (Eq. 8): exact label maps, noisy maps, cleanup, garment regions."""

import numpy as np
import pytest


from cha_core.separation.classify import (CLASS_COUNT, ClassifyConfig, KeyframeView, classify_mesh, face_labels,
                                          garment_regions, label_vertices, one_hot_probabilities, pose_into_keyframes,
                                          sample_bilinear, skin_canonical_mesh, vertex_class_scores)
from cha_core.data.frames import orbit_cameras, sample_poses
from cha_core.data.subjects import make_subject
from cha_core.render import CLASS_IDS, Renderer


@pytest.fixture(scope="module")
def scene():
    """A clothed subject in the A-pose and 2 clip poses, 3 orbit views each (96 px), with the
    renderer's label maps and per-vertex visibility (body and garments as separate meshes)."""
    subject = make_subject(11)
    rng = np.random.default_rng(0)
    poses = sample_poses(rng, subject, 2)
    posed = pose_into_keyframes(subject.avatar, [pose.params for pose in poses])
    splits = np.cumsum(subject.part_counts)[:-1]
    frames = []
    with Renderer() as renderer:
        for vertices in posed:
            for camera in orbit_cameras(rng, vertices, 3, 96):
                output = renderer.render(subject.scene(np.split(vertices, splits)), camera, subject.appearance,
                                         channels=("labels", "visibility"))
                frames.append((vertices, camera, output.labels, np.concatenate(output.visibility)))
        yield {"subject": subject, "frames": frames, "renderer": renderer,
               "vertices": subject.canonical_vertices(), "faces": subject.merged_faces().astype(np.int64),
               "truth": subject.vertex_labels().astype(np.int64)}


def _views(scene, frames, probabilities=None):
    return [KeyframeView(vertices, camera, one_hot_probabilities(labels) if probabilities is None else probabilities[i])
            for i, (vertices, camera, labels, _) in enumerate(frames)]


def test_bilinear_sampling_interpolates_and_clamps():
    probabilities = np.zeros((CLASS_COUNT, 2, 3), np.float32)
    probabilities[1, :, 1:] = 1.0
    samples = sample_bilinear(probabilities, np.array([[0.5, 0.0], [1.0, 1.0], [-5.0, 0.5], [9.0, 9.0]]))
    np.testing.assert_allclose(samples[:, 1], [0.5, 1.0, 0.0, 1.0])


def test_exact_label_maps_label_every_seen_vertex(scene):
    """With the renderer's own label maps, every vertex the frames see gets its true class (up to
    triangles on class boundaries), and the cleanup only helps."""
    frames, truth = scene["frames"], scene["truth"]
    scores, weights = vertex_class_scores(scene["faces"], _views(scene, frames), scene["renderer"],
                                          ClassifyConfig())
    seen = np.any([visibility for *_, visibility in frames], axis=0)
    assert seen.mean() > 0.4
    raw = scores.argmax(axis=1)
    assert (raw[seen] == truth[seen]).mean() > 0.95
    labels = label_vertices(scores, weights, scene["vertices"], scene["faces"])
    assert (labels[seen] == truth[seen]).mean() > 0.98
    assert set(np.unique(labels)) <= set(range(1, CLASS_COUNT))  # never background


def test_more_noisy_frames_give_higher_accuracy(scene):
    """Noisy probability maps (true class 0.35 + uniform noise over all classes): accuracy on the
    union of seen vertices grows with the number of keyframes, without cleanup."""
    frames, truth = scene["frames"], scene["truth"]
    rng = np.random.default_rng(5)
    noisy = []
    for _, camera, labels, _ in frames:
        noise = rng.uniform(0.0, 1.0, (CLASS_COUNT, camera.height, camera.width)).astype(np.float32)
        probabilities = 0.35 * one_hot_probabilities(labels) + noise
        noisy.append(probabilities / probabilities.sum(axis=0, keepdims=True))
    views = _views(scene, frames, noisy)
    # every third frame is a new pose: interleave so that each prefix sees the body from new yaws
    order = [0, 4, 8, 1, 5, 2, 6, 3, 7]
    seen_all = np.any([visibility for *_, visibility in frames], axis=0)
    seen_first = frames[order[0]][3]
    accuracy, accuracy_first = [], []
    no_cleanup = ClassifyConfig(smoothing_iterations=0, min_region_vertices=0)
    for count in (1, 3, 9):
        chosen = [views[index] for index in order[:count]]
        scores, _ = vertex_class_scores(scene["faces"], chosen, scene["renderer"], no_cleanup)
        labels = scores.argmax(axis=1)
        accuracy.append((labels[seen_all] == truth[seen_all]).mean())
        accuracy_first.append((labels[seen_first] == truth[seen_first]).mean())
    # more frames: more of the body seen, and the vertices seen from the start averaged over more views
    assert accuracy[0] < accuracy[1] < accuracy[2], str(accuracy)
    assert accuracy_first[0] < accuracy_first[1] < accuracy_first[2], str(accuracy_first)
    assert accuracy[2] > 0.8 and accuracy_first[2] > 0.8, str((accuracy, accuracy_first))


def test_cleanup_removes_islands_and_smooths():
    """A grid split in two classes, with noise flips and a small island: majority vote and island
    merging restore the two halves."""
    side = 30
    xs, ys = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    vertices = np.stack([xs.ravel(), ys.ravel(), np.zeros(side * side)], axis=1).astype(np.float64)
    index = np.arange(side * side).reshape(side, side)
    quads = np.stack([index[:-1, :-1].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel(), index[:-1, 1:].ravel()], 1)
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    truth = np.where(xs.ravel() < side // 2, CLASS_IDS["upper_garment"], CLASS_IDS["lower_garment"])
    labels = truth.copy()
    rng = np.random.default_rng(0)
    flips = rng.choice(len(labels), 60, replace=False)
    labels[flips] = CLASS_IDS["skin"]
    labels[(np.abs(xs.ravel() - 7) < 2) & (np.abs(ys.ravel() - 7) < 2)] = CLASS_IDS["dress"]  # 9-vertex island
    scores = np.eye(CLASS_COUNT)[labels]
    weights = np.ones(len(labels))
    weights[index[25:, 25:].ravel()] = 0.0  # an unseen corner: filled from its neighbours
    scores[weights == 0] = 0.0
    cleaned = label_vertices(scores, weights, vertices, faces, ClassifyConfig(smoothing_iterations=2,
                                                                              min_region_vertices=20))
    assert (cleaned == truth).mean() > 0.99
    raw = np.where(weights > 0, labels, -1)
    assert (raw == truth).mean() < 0.93
    regions = garment_regions(vertices, faces, cleaned)
    assert [region.class_name for region in regions] == ["upper_garment", "lower_garment"]
    for region in regions:
        assert region.components == 1
        assert (face_labels(truth, faces)[region.face_indices] == region.class_id).mean() > 0.97
        np.testing.assert_array_equal(region.mesh.vertices, vertices[region.vertex_indices])
    with pytest.raises(ValueError):
        label_vertices(scores * np.nan, weights, vertices, faces)
    with pytest.raises(ValueError):
        label_vertices(np.zeros_like(scores), np.zeros_like(weights), vertices, faces)
    with pytest.raises(ValueError):
        label_vertices(scores, weights, vertices, faces + len(vertices))


def test_face_labels_take_the_majority():
    labels = np.array([1, 1, 3, 4])
    np.testing.assert_array_equal(face_labels(labels, np.array([[0, 1, 2], [2, 3, 0], [2, 1, 0], [3, 2, 3]])),
                                  [1, 3, 1, 4])


def test_garment_meshes_of_the_subject_from_a_skinned_reconstruction(scene):
    """The subject's outer surface as one mesh (body + garments merged), skinned from the body by
    nearest-point weights, classified from all frames: each garment of the outfit comes out as a
    region made mostly of that garment's vertices."""
    subject, frames = scene["subject"], scene["frames"]
    avatar = skin_canonical_mesh(subject.avatar, scene["vertices"], scene["faces"])
    weights = avatar.body.skin_weights
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)
    poses = sample_poses(np.random.default_rng(0), subject, 2)
    posed = pose_into_keyframes(avatar, [pose.params for pose in poses])
    # nearest-point skinning moves garment vertices like their own weights do, within a few cm
    assert np.abs(posed[1] - frames[3][0]).max(axis=1).mean() < 0.03
    views = [KeyframeView(frame[0], frame[1], one_hot_probabilities(frame[2])) for frame in frames]
    labels, regions = classify_mesh(scene["vertices"], scene["faces"], views, scene["renderer"])
    expected = sorted(set(subject.garment_labels))
    assert sorted(region.class_id for region in regions) == expected
    counts = np.cumsum([0] + subject.part_counts)
    for region in regions:
        garment = subject.garment_labels.index(region.class_id)
        own = (region.vertex_indices >= counts[garment + 1]) & (region.vertex_indices < counts[garment + 2])
        # the rest are body vertices hidden under the garment (the merged mesh keeps them)
        assert own.sum() > 0.9 * subject.part_counts[garment + 1]
        assert region.mesh.faces.shape[0] == len(region.face_indices)
    with pytest.raises(ValueError):
        vertex_class_scores(scene["faces"], [KeyframeView(frames[0][0], frames[0][1],
                                                          np.zeros((CLASS_COUNT, 5, 5)))])
