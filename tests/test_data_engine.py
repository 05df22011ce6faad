"""Synthetic data engine: recon/seg/dynamics sets generate, reload, agree with themselves, repeat."""

import numpy as np
import pytest


from cha_core.data import (DynamicsConfig, DynamicsDataset, FrameSetConfig, ReconDataset,  # noqa: E402
                           SegDataset, SubjectConfig, generate_dynamics, generate_frame_set, item_seed)
from cha_core.data.sets import load_simulator  # noqa: E402
from cha_core.garments import HOOD_RANGES  # noqa: E402
from cha_core.render import CLASS_IDS, Camera  # noqa: E402

RECON = FrameSetConfig(subjects=1, views=2, poses=1, resolution=96, seed=5,
                       subject=SubjectConfig(dress_probability=0.0))


def skinning_simulator(avatar, garment_index, params, body_vertices, fps):
    """Stand-in simulator for the plug-point test: the garment follows the body by skinning."""
    from cha_core.drive.poser import AvatarPoser

    poser = AvatarPoser(avatar)
    return np.stack([poser.pose(frame)[1][garment_index] for frame in params])


@pytest.fixture(scope="module")
def anny():
    from cha_core.body.anny_backend import AnnyBody

    return AnnyBody()


@pytest.fixture(scope="module")
def recon_dir(tmp_path_factory, anny):
    data_dir = tmp_path_factory.mktemp("data")
    report = generate_frame_set("recon", RECON, data_dir, anny=anny, progress=False)
    assert report.items == 1 and report.bytes > 50_000 and report.seconds > 0
    return data_dir


def test_recon_set_reloads_with_shapes(recon_dir):
    dataset = ReconDataset(recon_dir / "recon")
    assert len(dataset) == 1
    item = dataset[0]
    vertex_count = len(item["canonical_vertices"])
    poses, views, size = RECON.poses + 1, RECON.views, RECON.resolution
    expected = {"canonical_vertices": ((vertex_count, 3), np.float32), "vertex_labels": ((vertex_count,), np.uint8),
                "posed_vertices": ((poses, vertex_count, 3), np.float32),
                "smplx_body_pose": ((poses, 21, 3), np.float32), "smplx_transl": ((poses, 3), np.float32),
                "camera_intrinsics": ((poses, views, 3, 3), np.float32),
                "camera_rotation": ((poses, views, 3, 3), np.float32),
                "rgb": ((poses, views, size, size, 3), np.uint8),
                "normal": ((poses, views, size, size, 3), np.float16),
                "depth": ((poses, views, size, size), np.float32),
                "labels": ((poses, views, size, size), np.uint8), "mask": ((poses, views, size, size), bool),
                "visibility": ((poses, views, vertex_count), bool), "phenotype": ((6,), np.float32)}
    for key, (shape, dtype) in expected.items():
        assert item[key].shape == shape and item[key].dtype == dtype, key
    assert item["faces"].min() >= 0 and item["faces"].max() < vertex_count
    assert item["part_counts"].sum() == vertex_count and len(item["part_counts"]) == 3   # body, bottom, top
    body_count = item["part_counts"][0]
    assert set(np.unique(item["vertex_labels"][:body_count])) == {CLASS_IDS[c] for c in ("skin", "hair", "shoes")}
    assert item["meta"]["poses"][0]["source"] == "a-pose" and len(item["meta"]["outfit"]) == 2
    age = item["meta"]["phenotype"]["age"]
    assert 2 / 3 <= age <= 1.0
    # the A-pose frame keeps the body upright and near the canonical shape
    heights = item["posed_vertices"][0][:, 1]
    assert 1.3 < heights.max() - heights.min() < 2.1
    assert item["mask"].mean() > 0.05 and np.array_equal(item["mask"], item["labels"] > 0)
    assert np.abs(np.linalg.norm(item["normal"][item["mask"]].astype(np.float32), axis=-1) - 1).max() < 0.02
    assert (item["depth"][item["mask"]] > 0.5).all() and (item["depth"][~item["mask"]] == 0).all()


def test_labels_agree_between_mesh_and_images(recon_dir):
    item = ReconDataset(recon_dir / "recon")[0]
    size = RECON.resolution
    for label in (CLASS_IDS["upper_garment"], CLASS_IDS["lower_garment"], CLASS_IDS["skin"]):
        members = item["vertex_labels"] == label
        checked = 0
        for pose in range(RECON.poses + 1):
            for view in range(RECON.views):
                camera = Camera(size, size, item["camera_rotation"][pose, view].astype(np.float64),
                                item["camera_translation"][pose, view].astype(np.float64),
                                intrinsics=item["camera_intrinsics"][pose, view].astype(np.float64))
                pixels, _ = camera.project(item["posed_vertices"][pose][members].astype(np.float64))
                splat = np.zeros((size, size), bool)
                columns, rows = np.round(pixels).astype(int).T
                inside = (columns >= 0) & (columns < size) & (rows >= 0) & (rows < size)
                for dx in (-1, 0, 1):
                    for dy in (-1, 0, 1):
                        splat[np.clip(rows[inside] + dy, 0, size - 1), np.clip(columns[inside] + dx, 0, size - 1)] = True
                labelled = item["labels"][pose, view] == label
                if labelled.sum() < 20:
                    continue
                # pixels of this class are covered by its projected vertices
                assert splat[labelled].mean() > 0.97
                # and its visible vertices land on (or next to, at silhouettes) pixels of this class
                near_labelled = np.zeros_like(labelled)
                for dx in (-1, 0, 1):
                    for dy in (-1, 0, 1):
                        near_labelled |= np.roll(labelled, (dy, dx), axis=(0, 1))
                seen = item["visibility"][pose, view][members] & inside
                assert near_labelled[rows[seen], columns[seen]].mean() > 0.95
                checked += 1
        assert checked >= 2


def test_same_seed_same_bytes(recon_dir, tmp_path, anny):
    generate_frame_set("recon", RECON, tmp_path, anny=anny, progress=False)
    first, second = recon_dir / "recon", tmp_path / "recon"
    assert (first / "subject_00000.npz").read_bytes() == (second / "subject_00000.npz").read_bytes()
    assert (first / "index.json").read_text() == (second / "index.json").read_text()
    assert item_seed(5, "recon", 0) != item_seed(6, "recon", 0) != item_seed(5, "seg", 0)


def test_seg_set_items_are_images(tmp_path, anny):
    config = FrameSetConfig(subjects=1, views=2, poses=0, resolution=64, seed=2)
    generate_frame_set("seg", config, tmp_path, anny=anny, progress=False)
    dataset = SegDataset(tmp_path / "seg")
    assert len(dataset) == 2
    sample = dataset[1]
    assert sample["rgb"].shape == (64, 64, 3) and sample["labels"].shape == (64, 64)
    assert sample["visibility"].shape == sample["vertex_labels"].shape
    assert sample["meta"]["view"] == 1 and 0 < sample["mask"].mean() < 0.9
    assert "normal" not in sample and "posed_vertices" not in dataset._arrays(0)
    with pytest.raises(IndexError):
        dataset[2]


def test_dynamics_set_with_plugged_simulator(tmp_path, anny):
    from cha_core.drive.poser import AvatarPoser

    config = DynamicsConfig(sequences=1, frames=6, seed=3, clips=("deepmimic_walk",),
                            simulator="test_data_engine:skinning_simulator")
    report = generate_dynamics(config, tmp_path, anny=anny, progress=False)
    assert report.items == 1
    dataset = DynamicsDataset(tmp_path / "dynamics")
    item = dataset[0]
    frames, body_count = 6, len(item["body_rest_vertices"])
    garment_count = len(item["garment_rest_vertices"])
    assert item["body_vertices"].shape == (frames, body_count, 3) and item["body_vertices"].dtype == np.float32
    assert item["smplx_body_pose"].shape == (frames, 21, 3) and item["smplx_transl"].shape == (frames, 3)
    assert item["garment_simulated"].shape == (frames, garment_count, 3)
    assert item["garment_faces"].max() < garment_count and float(item["fps"]) == 30.0
    density, mu, lam, bending, _ = item["material"]
    for value, key in ((density, "density"), (mu, "lame_mu"), (lam, "lame_lambda"), (bending, "bending_stiffness")):
        assert HOOD_RANGES[key].low * 0.999 <= value <= HOOD_RANGES[key].high * 1.001
    meta = item["meta"]
    assert meta["clip"] == "deepmimic_walk" and meta["simulated"] and meta["frames"] == frames
    avatar = dataset.avatar(0)
    assert len(avatar.garments) == 1 and avatar.garments[0].density == pytest.approx(float(density), rel=1e-5)
    # the stored body sequence is the avatar posed by the stored motion
    from cha_core.body.smplx_layout import SmplxParams

    params = SmplxParams(global_orient=item["smplx_global_orient"][-1], body_pose=item["smplx_body_pose"][-1],
                         transl=item["smplx_transl"][-1])
    body, _ = AvatarPoser(avatar).pose(params)
    np.testing.assert_allclose(body, item["body_vertices"][-1], atol=1e-4)
    walked = np.linalg.norm(item["smplx_transl"][-1] - item["smplx_transl"][0])
    assert walked > 0.02


def test_cli_dynamics_without_simulator_and_preview(tmp_path, recon_dir, capsys):
    from cha_ros.data_cli import main

    assert main(["dynamics", "--sequences", "1", "--frames", "3", "--seed", "1", "--out", str(tmp_path)]) == 0
    table = capsys.readouterr().out
    assert "dynamics" in table and "s/item" in table
    item = DynamicsDataset(tmp_path / "dynamics")[0]
    assert "garment_simulated" not in item and not item["meta"]["simulated"]
    assert len(item["body_vertices"]) <= 3
    assert main(["preview", "--data", str(recon_dir), "--out", str(tmp_path / "preview")]) == 0
    sheet = tmp_path / "preview" / "contact_sheet.png"
    assert sheet.stat().st_size > 10_000


def test_bad_configs_rejected(tmp_path):
    with pytest.raises(ValueError):
        FrameSetConfig(views=0).validate()
    with pytest.raises(ValueError):
        DynamicsConfig(frames=1).validate()
    with pytest.raises(ValueError):
        load_simulator("no_function_named")
    with pytest.raises(ValueError):
        generate_frame_set("depth", RECON, tmp_path)
    with pytest.raises(FileNotFoundError):
        ReconDataset(tmp_path)
