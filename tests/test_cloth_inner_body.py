"""Inner body: reconstructed head + body-model body, screened Poisson, nearest-point skinning."""

import numpy as np
import pytest
import trimesh


from cha_core.separation.inner_body import InnerBodyConfig, build_inner_body, head_vertices
from cha_core.data.subjects import make_subject
from cha_core.garments import GarmentBody
from cha_core.garments.geometry import SurfaceQuery
from cha_core.render import CLASS_IDS


@pytest.fixture(scope="module")
def reconstruction():
    """The clothed subject's merged mesh as a stand-in reconstruction, with a 2 cm thick hair
    volume on the scalp that the body model does not have."""
    subject = make_subject(11)
    body = GarmentBody.from_avatar(subject.avatar)
    vertices = subject.canonical_vertices().astype(np.float64)
    labels = subject.vertex_labels()
    count = len(body.vertices)
    hair = np.zeros(len(vertices), bool)
    hair[:count] = labels[:count] == CLASS_IDS["hair"]
    vertices[hair] += 0.02 * body.normals[hair[:count]]
    faces = subject.merged_faces().astype(np.int64)
    inner = build_inner_body(subject.avatar, vertices, faces, labels)
    return {"subject": subject, "body": body, "vertices": vertices, "faces": faces, "labels": labels,
            "hair": hair, "inner": inner}


@pytest.mark.slow
def test_inner_body_is_closed_and_skinned(reconstruction):
    inner, subject = reconstruction["inner"], reconstruction["subject"]
    mesh = trimesh.Trimesh(inner.vertices, inner.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0.02  # outward oriented, a whole body (m^3)
    np.testing.assert_allclose(inner.skin_weights.sum(axis=1), 1.0, atol=1e-5)
    assert inner.skin_bones.max() < subject.avatar.skeleton.bone_count
    # the top of the head follows head bones, the lowest point a foot
    names = subject.avatar.skeleton.names
    height = inner.vertices @ reconstruction["body"].up
    dominant = inner.skin_bones[np.arange(len(inner.vertices)), inner.skin_weights.argmax(axis=1)]
    assert names[dominant[height.argmax()]].startswith(("head", "neck", "eye", "jaw"))
    assert names[dominant[height.argmin()]].startswith(("foot", "toe"))


@pytest.mark.slow
def test_inner_body_takes_the_head_from_the_reconstruction_and_the_rest_from_the_body(reconstruction):
    inner, body = reconstruction["inner"], reconstruction["body"]
    surface = SurfaceQuery(inner.vertices, inner.faces)
    hair_points = reconstruction["vertices"][reconstruction["hair"]]
    assert np.abs(surface.signed_distance(hair_points)).mean() < 0.004  # covers the hair, not the scalp
    torso = body.group_weight["torso"] > 0.9
    distance = np.abs(surface.signed_distance(body.vertices[torso]))
    assert distance.mean() < 0.003 and np.percentile(distance, 95) < 0.006  # the body, not the garments
    # the garments lie outside the inner body
    count = len(body.vertices)
    garment_points = reconstruction["vertices"][count:]
    assert np.mean(surface.signed_distance(garment_points) > -0.002) > 0.97


def test_head_region_and_bad_input(reconstruction):
    body, vertices = reconstruction["body"], reconstruction["vertices"]
    head = head_vertices(body, vertices, None, 0.5)
    assert head[:len(body.vertices)].sum() == (body.group_weight["head"] > 0.5).sum()
    height = vertices @ body.up
    assert np.percentile(height[head], 5) > np.percentile(height[~head], 95)  # the head sits on top
    subject = reconstruction["subject"]
    with pytest.raises(ValueError):
        build_inner_body(subject.avatar, vertices * np.nan, reconstruction["faces"])
    with pytest.raises(ValueError):
        build_inner_body(subject.avatar, vertices + np.array([10.0, 0, 0]), reconstruction["faces"])
    with pytest.raises(ValueError):
        InnerBodyConfig(poisson_depth=3).validate()
