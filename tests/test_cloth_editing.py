"""Clothing editing (cha_core.editing.operations): try-on onto a larger body, resizing, material change,
save/load round trip, bad inputs, and the dynamics network animating a swapped garment."""
from __future__ import annotations

import numpy as np
import pytest

from cha_core.avatar import load_avatar, save_avatar
from cha_core.body.anny_backend import AnnyBody
from cha_core.avatar.body_avatar import make_body_avatar
from cha_core.editing.operations import (apply_edit, change_material, describe_garments, find_garment, hem_height,
                                         resize_garment, swap_garment)
from cha_core.garments import GarmentBody, GarmentSize, make_garment
from cha_core.garments.geometry import SurfaceQuery, boundary_loops, corner_angles, edges_with_counts
from cha_core.garments.templates import MIN_CLEARANCE_M

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def bodies():
    anny = AnnyBody()
    small = make_body_avatar({"height": 0.2, "weight": 0.2}, "small", anny)
    large = make_body_avatar({"height": 0.85, "weight": 0.9, "muscle": 0.7}, "large", anny)
    pants = make_garment("pants", small, GarmentSize(ease_m=0.015))
    small.garments = [pants, make_garment("tshirt", small, GarmentSize(ease_m=0.02), inner=[pants],
                                          material="jersey")]
    return small, large


@pytest.fixture(scope="module")
def dressed_large(bodies):
    small, large = bodies
    return swap_garment(small, "tshirt", swap_garment(small, "pants", large))


def body_distance(avatar, garment):
    mesh = avatar.garments[find_garment(avatar, garment)].mesh
    return GarmentBody.from_avatar(avatar).query.signed_distance(mesh.vertices)


def assert_manifold(mesh):
    _, counts = edges_with_counts(mesh.faces)
    assert counts.max() <= 2
    assert len(np.unique(mesh.faces)) == len(mesh.vertices)


def test_try_on_onto_a_larger_body_clears_it_and_keeps_the_topology(bodies, dressed_large):
    small, large = bodies
    original_large = [g.name for g in large.garments], large.version
    assert [g.name for g in dressed_large.garments] == ["pants", "tshirt"]  # inner layer first
    assert dressed_large.version == large.version + 2 and dressed_large.avatar_id == "large"
    assert original_large == ([], 1)  # the input avatar is untouched
    for name in ("pants", "tshirt"):
        source = small.garments[find_garment(small, name)]
        swapped = dressed_large.garments[find_garment(dressed_large, name)]
        np.testing.assert_array_equal(swapped.mesh.faces, source.mesh.faces)
        distance = body_distance(dressed_large, name)
        assert distance.min() >= MIN_CLEARANCE_M - 1e-4, f"{name} vertex inside the target body"
        # the fit (ease) carries over in metres, the garment grows with the body
        assert abs(np.median(distance) - np.median(body_distance(small, name))) < 0.004
        assert np.ptp(swapped.mesh.vertices[:, 1]) > 1.1 * np.ptp(source.mesh.vertices[:, 1])
        angles = corner_angles(swapped.mesh.vertices.astype(np.float64), swapped.mesh.faces).min(axis=1)
        assert angles.min() > 5.0 and (angles < 10.0).mean() < 1e-3, f"{name}: thin triangles after the swap"
        weights = swapped.mesh.skin_weights
        assert np.allclose(weights.sum(axis=1), 1.0, atol=1e-4) and swapped.material_preset == source.material_preset
    # the outer layer stays outside the inner one away from the pants' rims
    pants, tshirt = dressed_large.garments
    pants_query = SurfaceQuery(pants.mesh.vertices, pants.mesh.faces)
    distance, closest, _, _ = pants_query.nearest(tshirt.mesh.vertices)
    rim = pants.mesh.vertices[np.concatenate(boundary_loops(pants.mesh.faces))]
    far_from_rim = np.min(np.linalg.norm(closest[:, None] - rim[None, ::4], axis=2), axis=1) > 0.02
    over_pants = far_from_rim & (np.abs(distance) < 0.03)
    assert over_pants.sum() > 500 and (distance[over_pants] > 0).all()


def test_swap_replaces_the_garment_of_the_same_class(bodies, dressed_large):
    small, _ = bodies
    dress_wearer = small.__class__(**{**small.__dict__, "garments": []})
    dress_wearer.garments = [make_garment("dress", small, GarmentSize(ease_m=0.02), material="silk")]
    dressed = swap_garment(dress_wearer, "dress", dressed_large)
    assert [(g.name, g.garment_type) for g in dressed.garments] == [("dress", "dress")]
    assert body_distance(dressed, "dress").min() >= MIN_CLEARANCE_M - 1e-4
    back = swap_garment(dressed_large, "tshirt", dressed, name="shirt")
    assert [g.name for g in back.garments] == ["shirt"]
    # looser pants swapped in under the worn tshirt push the tshirt out with them
    baggy = swap_garment(resize_garment(small, "pants", looser_m=0.02), "pants", dressed_large)
    assert [g.name for g in baggy.garments] == ["pants", "tshirt"]
    assert body_distance(baggy, "pants").mean() > body_distance(dressed_large, "pants").mean() + 0.015
    assert body_distance(baggy, "tshirt").mean() > body_distance(dressed_large, "tshirt").mean() + 0.002


def test_looser_raises_the_body_distance_by_the_requested_amount(dressed_large):
    before = body_distance(dressed_large, "pants")
    looser = resize_garment(dressed_large, "pants", looser_m=0.01)
    after = body_distance(looser, "pants")
    assert abs((after.mean() - before.mean()) - 0.01) < 0.002
    tighter = resize_garment(dressed_large, "pants", looser_m=-0.03)
    assert body_distance(tighter, "pants").min() >= MIN_CLEARANCE_M - 1e-4
    assert body_distance(tighter, "pants").mean() < before.mean() - 0.005
    # the tshirt over the loosened pants is pushed out with them
    assert body_distance(looser, "tshirt").mean() > body_distance(dressed_large, "tshirt").mean()
    assert looser.version == dressed_large.version + 1


@pytest.mark.parametrize(("garment", "change"), [("tshirt", 0.05), ("pants", 0.06), ("pants", -0.1),
                                                 ("tshirt", -0.04)])
def test_longer_and_shorter_move_the_hem_and_keep_a_clean_manifold(dressed_large, garment, change):
    edited = resize_garment(dressed_large, garment, longer_m=change)
    drop = hem_height(dressed_large, garment) - hem_height(edited, garment)
    assert abs(drop - change) < 0.01, f"hem moved {drop:.3f} m for {change} m"
    before = dressed_large.garments[find_garment(dressed_large, garment)].mesh
    after = edited.garments[find_garment(edited, garment)].mesh
    assert_manifold(after)
    assert len(boundary_loops(after.faces)) == len(boundary_loops(before.faces))
    assert (len(after.vertices) > len(before.vertices)) == (change > 0)
    assert body_distance(edited, garment).min() >= MIN_CLEARANCE_M - 1e-4
    assert after.skin_weights.shape[0] == len(after.vertices)


def test_material_presets_and_parameters_are_validated(dressed_large):
    silk = change_material(dressed_large, "tshirt", preset="silk")
    garment = silk.garments[find_garment(silk, "tshirt")]
    assert garment.material_preset == "silk" and garment.density == pytest.approx(0.06)
    assert garment.material().bending_stiffness == pytest.approx(2.0e-7)
    heavy = change_material(silk, "tshirt", density=0.5, lame_mu=30_000.0)
    garment = heavy.garments[find_garment(heavy, "tshirt")]
    assert garment.material_preset == "custom" and garment.density == 0.5 and garment.lame_mu == 30_000.0
    assert garment.bending_stiffness == pytest.approx(2.0e-7)  # the rest stays silk
    assert heavy.version == silk.version + 1 == dressed_large.version + 2
    untouched = dressed_large.garments[find_garment(dressed_large, "tshirt")]
    assert untouched.material_preset == "jersey"
    with pytest.raises(ValueError, match=r"density=5.0 outside \[0.043, 0.7\]"):
        change_material(dressed_large, "tshirt", density=5.0)
    with pytest.raises(ValueError, match="bending_stiffness"):
        change_material(dressed_large, "tshirt", preset="denim", bending_stiffness=1.0)
    with pytest.raises(ValueError, match="unknown material preset 'wool'"):
        change_material(dressed_large, "tshirt", preset="wool")
    with pytest.raises(ValueError, match="unknown material parameter"):
        change_material(dressed_large, "tshirt", stiffness=1.0)
    with pytest.raises(ValueError, match="finite"):
        change_material(dressed_large, "tshirt", lame_mu=float("nan"))


def test_edits_survive_a_save_load_round_trip(dressed_large, tmp_path):
    edited = apply_edit(dressed_large, {"op": "material", "garment": "pants", "preset": "denim"})
    edited = apply_edit(edited, {"op": "resize", "garment": "pants", "longer_m": -0.05, "looser_m": 0.005})
    loaded = load_avatar(save_avatar(edited, tmp_path / "edited.npz"))
    assert loaded.version == dressed_large.version + 2
    for saved, original in zip(loaded.garments, edited.garments):
        np.testing.assert_allclose(saved.mesh.vertices, original.mesh.vertices)
        np.testing.assert_array_equal(saved.mesh.faces, original.mesh.faces)
        assert saved.material() == original.material()
    assert describe_garments(loaded)[0]["material"] == "denim"
    onto = apply_edit(loaded, {"op": "swap", "garment": "tshirt", "from": str(tmp_path / "edited.npz"),
                               "name": "second-shirt"})
    assert [g.name for g in onto.garments] == ["pants", "second-shirt"]


@pytest.mark.parametrize(("call", "message"), [
    (lambda a: resize_garment(a, "hat", looser_m=0.01), "no garment 'hat'.*pants"),
    (lambda a: resize_garment(a, "pants", looser_m=float("inf")), "finite"),
    (lambda a: resize_garment(a, "pants", longer_m=0.9), r"longer_m must lie in"),
    (lambda a: resize_garment(a, "tshirt", longer_m=-0.3), "at most .* m shorter"),
    (lambda a: resize_garment(a, "pants", longer_m=0.25), "soles"),
    (lambda a: apply_edit(a, {"op": "paint", "garment": "pants"}), "unknown edit op 'paint'"),
    (lambda a: apply_edit(a, {"op": "resize", "garment": "pants", "wider": 1}), "does not take"),
    (lambda a: apply_edit(a, {"op": "resize", "garment": "pants", "looser_m": "lots"}), "must be a number"),
    (lambda a: apply_edit(a, {"op": "material", "preset": "silk"}), "needs a 'garment'"),
    (lambda a: apply_edit(a, {"op": "swap", "garment": "pants"}), "needs 'from'"),
    (lambda a: apply_edit(a, ["material"]), "mapping"),
    (lambda a: apply_edit(a, {"op": "swap", "garment": "pants", "from": "x.npz", "name": 5}), "'name' must be"),
])
def test_bad_inputs_raise_clear_errors(dressed_large, call, message):
    with pytest.raises(ValueError, match=message):
        call(dressed_large)


def test_try_on_needs_one_body_topology(bodies, dressed_large):
    small, _ = bodies
    other = small.__class__(**{**dressed_large.__dict__})
    other.body = other.body.__class__(**{**other.body.__dict__, "faces": other.body.faces[:-1]})
    with pytest.raises(ValueError, match="different meshes"):
        swap_garment(small, "tshirt", other)
    with pytest.raises(ValueError, match="smoothing_iterations"):
        swap_garment(small, "tshirt", dressed_large, smoothing_iterations=-1)


@pytest.mark.slow
def test_the_dynamics_network_animates_a_swapped_garment(bodies):
    from cha_core.body.smplx_layout import SmplxParams
    from cha_core.dynamics.inference import DEFAULT_CHECKPOINT
    from cha_core.dynamics.runtime import AnimatorConfig, GarmentAnimator
    from cha_core.dynamics.tiers import DeadlineConfig

    small, large = bodies
    avatar = swap_garment(small, "tshirt", large)
    animator = GarmentAnimator(AnimatorConfig(solver="network", checkpoint=str(DEFAULT_CHECKPOINT),
                                              deadline=DeadlineConfig(enabled=False)))
    assert animator.set_avatar(avatar)
    inside = []
    for index in range(30):
        params = SmplxParams(transl=np.array([0.0, 0.0, 0.01 * index], np.float32))
        params.global_orient[:] = (0.0, 0.02 * index, 0.0)
        params.body_pose[16] = (0.0, 0.0, -0.3 * np.sin(index / 6))  # left shoulder
        frame = animator.animate(params, index / 30.0)
        garment = frame.garments[0]
        assert np.all(np.isfinite(garment))
        inside.append(float((SurfaceQuery(frame.body, avatar.body.faces).signed_distance(garment) < 0).mean()))
    assert max(inside) < 0.02, f"up to {max(inside):.1%} of the swapped tshirt inside the body"
