"""Garment templates: mesh quality, clearance from the body, layering, skinning, sizes, materials."""

import numpy as np
import pytest


from cha_core.garments import (GARMENT_TYPES, HOOD_RANGES, MATERIAL_PRESETS, GarmentBody,  # noqa: E402
                               GarmentSize, make_garment, sample_material)
from cha_core.garments import geometry  # noqa: E402

EXPECTED_LOOPS = {"tshirt": 4, "longsleeve": 4, "tanktop": 4, "pants": 3, "shorts": 3, "skirt": 2,
                  "dress": 4}


@pytest.fixture(scope="module")
def body():
    from cha_core.avatar.body_avatar import make_body_avatar

    return GarmentBody.from_avatar(make_body_avatar(None, "garment-test"))


@pytest.fixture(scope="module")
def garments(body):
    built = {"pants": make_garment("pants", body)}
    for garment_type in GARMENT_TYPES:
        inner = [built["pants"]] if garment_type in ("tshirt", "longsleeve", "tanktop") else []
        built[garment_type] = make_garment(garment_type, body, inner=inner)
    return built


@pytest.mark.parametrize("garment_type", GARMENT_TYPES)
def test_mesh_is_clean(garments, garment_type):
    garment = garments[garment_type]
    vertices, faces = garment.mesh.vertices.astype(np.float64), garment.mesh.faces
    assert 2000 <= len(vertices) <= 8000
    quality = geometry.triangle_quality(vertices, faces)
    assert quality["min_area"] > 1e-9
    assert quality["min_angle_deg"] > 5.0
    assert quality["edge_cv"] < 0.25
    _, counts = geometry.edges_with_counts(faces)
    assert counts.max() <= 2
    assert len(geometry.boundary_loops(faces)) == EXPECTED_LOOPS[garment_type]
    assert len(np.unique(faces)) == len(vertices)


@pytest.mark.parametrize("garment_type", GARMENT_TYPES)
def test_clear_of_body_and_skinned(body, garments, garment_type):
    garment = garments[garment_type]
    distance = body.query.signed_distance(garment.mesh.vertices.astype(np.float64))
    assert distance.min() >= 0.002
    garment.mesh.validate(body.skeleton.bone_count)
    assert garment.mesh.skin_weights.min() >= 0.0
    np.testing.assert_allclose(garment.mesh.skin_weights.sum(axis=1), 1.0, atol=1e-4)
    assert garment.layer == (1 if garment_type in ("tshirt", "longsleeve", "tanktop") else 0)


def test_tops_stay_outside_pants(garments):
    pants = garments["pants"]
    query = geometry.SurfaceQuery(pants.mesh.vertices, pants.mesh.faces)
    rim = pants.mesh.vertices[np.concatenate(geometry.boundary_loops(pants.mesh.faces))]
    for garment_type in ("tshirt", "longsleeve", "tanktop"):
        top = garments[garment_type].mesh.vertices.astype(np.float64)
        distance, closest, _, _ = query.nearest(top)
        rim_distance = np.linalg.norm(closest[:, None] - rim[None], axis=2).min(axis=1)
        overlapping = (np.abs(distance) < 0.05) & (rim_distance > 0.015)
        assert overlapping.sum() > 100      # the hem really overlaps the pants waist
        assert distance[overlapping].min() > 0.002


def test_looser_size_is_farther_from_body(body):
    means = []
    for ease in (0.005, 0.035):
        garment = make_garment("tshirt", body, GarmentSize(ease_m=ease))
        means.append(body.query.signed_distance(garment.mesh.vertices.astype(np.float64)).mean())
    assert means[1] > means[0] + 0.02


@pytest.mark.parametrize("garment_type", ["pants", "skirt", "tshirt"])
def test_longer_length_lowers_hem(body, garment_type):
    lowest = []
    for length in (0.8, 1.2):
        garment = make_garment(garment_type, body, GarmentSize(length=length))
        lowest.append(((garment.mesh.vertices - body.centre) @ body.up).min())
    assert lowest[1] < lowest[0] - 0.03


def test_generation_is_deterministic(body):
    first = make_garment("dress", body, GarmentSize(ease_m=0.02), material="silk")
    second = make_garment("dress", body, GarmentSize(ease_m=0.02), material="silk")
    np.testing.assert_array_equal(first.mesh.vertices, second.mesh.vertices)
    np.testing.assert_array_equal(first.mesh.faces, second.mesh.faces)
    assert first.material_preset == "silk" and first.density == MATERIAL_PRESETS["silk"].density


def test_materials_within_hood_ranges():
    for preset in MATERIAL_PRESETS.values():
        preset.validate()
    rng = np.random.default_rng(3)
    samples = [sample_material(rng) for _ in range(400)]
    for key, bounds in HOOD_RANGES.items():
        values = np.array([getattr(sample, key) for sample in samples])
        assert values.min() >= bounds.low and values.max() <= bounds.high
        centre = np.sqrt(bounds.low * bounds.high) if bounds.log else 0.5 * (bounds.low + bounds.high)
        assert abs(np.median(values) / centre - 1.0) < 0.25
    around = [sample_material(rng, "denim") for _ in range(50)]
    assert all(sample.name == "denim" for sample in around)
    assert np.mean([sample.density for sample in around]) > np.mean([s.density for s in samples])
    again = sample_material(np.random.default_rng(3))
    assert again == samples[0]


def test_unknown_inputs_rejected(body):
    with pytest.raises(ValueError):
        make_garment("poncho", body)
    with pytest.raises(ValueError):
        make_garment("tshirt", body, material="leather")
    with pytest.raises(ValueError):
        make_garment("tshirt", body, GarmentSize(ease_m=-0.01))


def test_preview_png(tmp_path, body, garments):
    from cha_core.garments.preview import write_garment_preview

    built = garments
    items = [built[name] for name in ("pants", "tshirt", "skirt", "dress")]
    path = write_garment_preview(tmp_path / "garments.png", body, items, outfits=[[0, 1], [2], [3]])
    assert path.stat().st_size > 10_000
