"""Reconstruction training on a tiny generated recon set: both stages lower their loss, the
checkpoint resumes, and the trained networks reconstruct a closed, skinned canonical mesh."""

import numpy as np
import pytest
import torch
import trimesh


from cha_core.data import FrameSetConfig, SubjectConfig, generate_frame_set  # noqa: E402
from cha_core.recon.dataset import PrepareConfig, SubjectCache, prepare_set  # noqa: E402
from cha_core.recon.model import ImplicitConfig, NormalNetConfig  # noqa: E402
from cha_core.recon.reconstruct import BodyPrior, Reconstructor  # noqa: E402
from cha_core.recon.surface import ExtractionConfig  # noqa: E402
from cha_core.recon.train import ImplicitTrainer, NormalTrainer, TrainConfig, predict_normals  # noqa: E402

pytestmark = pytest.mark.slow

SET = FrameSetConfig(subjects=1, views=4, poses=1, resolution=64, seed=3, subject=SubjectConfig(dress_probability=0.0))
PREPARE = PrepareConfig(image_size=64, surface=400, near=400, far=200, uniform=100)


@pytest.fixture(scope="module")
def anny():
    from cha_core.body.anny_backend import AnnyBody

    return AnnyBody()


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


@pytest.fixture(scope="module")
def cache(data_dir, anny, one_torch_thread_for_the_module):
    generate_frame_set("recon", SET, data_dir, anny=anny, progress=False)
    directory = prepare_set(data_dir / "recon", PREPARE, progress=False, anny=anny)
    arrays = SubjectCache(directory).subjects[0]
    # the prepared supervision: posed-space SDF per pose; surface samples skinned to a pose stay
    # within millimetres of that pose's clothed surface (garment weights differ from the body's)
    assert arrays["sdf"].shape == (2, 1100) and np.abs(arrays["sdf"][:, :400]).mean() < 3e-3
    assert np.all(arrays["sdf"][:, 400:] < 0.8)
    return SubjectCache(directory)


def test_both_stages_lower_the_loss_and_resume(cache, tmp_path):
    normal = NormalTrainer(cache, NormalNetConfig(width=8), TrainConfig(steps=30, batch=4, learning_rate=3e-3))
    before = normal.evaluation_loss()
    normal.run(progress=False)
    assert normal.evaluation_loss() < 0.9 * before

    predicted = predict_normals(normal.model, cache, progress=False)
    assert predicted[0].shape == (8, 64, 64, 4) and np.isfinite(predicted[0].astype(np.float32)).all()
    config = TrainConfig(steps=40, points=256, surface_points=64, max_frames=3, learning_rate=2e-3)
    implicit = ImplicitTrainer(cache, ImplicitConfig(hidden=64, layers=2), config, predicted)
    before = implicit.evaluation_loss()
    implicit.run(steps=20, progress=False, checkpoint=tmp_path / "implicit.pt")
    resumed = ImplicitTrainer(cache, ImplicitConfig(hidden=64, layers=2), config, predicted)
    resumed.restore(torch.load(tmp_path / "implicit.pt", weights_only=False))
    assert resumed.step == 20 and len(resumed.history) == 20
    assert resumed.evaluation_loss() == pytest.approx(implicit.evaluation_loss(), rel=1e-6)
    resumed.run(progress=False)
    assert resumed.step == 40
    assert resumed.evaluation_loss() < 0.9 * before

    arrays = cache.subjects[0]
    body = BodyPrior(arrays["body_vertices"], arrays["body_faces"], arrays["skin_bones"], arrays["skin_weights"],
                     arrays["skinning"].shape[1])
    frames = cache.keyframes(0, [0, 2, 5])
    frames.normal = None
    reconstructor = Reconstructor(normal.model, resumed.model, ExtractionConfig(resolution=32, coarse=8))
    mesh = reconstructor.reconstruct(frames, body)
    assert trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).is_watertight
    assert np.allclose(mesh.skin_weights.sum(axis=1), 1.0, atol=1e-3)
    assert set(mesh.seconds) == {"normals", "image_features", "surface", "skinning"}


def test_make_keyframes_reproduces_the_cached_frames(cache, data_dir, anny):
    from cha_core.avatar.body_avatar import make_body_avatar
    from cha_core.data import ReconDataset
    from cha_core.recon.frames import scaled_camera
    from cha_core.recon.reconstruct import make_keyframes
    from cha_core.render import Renderer

    item = ReconDataset(data_dir / "recon")[0]
    body = BodyPrior.from_avatar(make_body_avatar(item["meta"]["phenotype"], "test", anny))
    pose, views = 1, [0, 3]
    cameras = [scaled_camera(item["camera_intrinsics"][pose, v], item["camera_rotation"][pose, v],
                             item["camera_translation"][pose, v], 64, 64) for v in views]
    with Renderer() as renderer:
        frames = make_keyframes(renderer, body, item["rgb"][pose, views], cameras,
                                item["smplx_global_orient"][[pose] * 2], item["smplx_body_pose"][[pose] * 2],
                                item["smplx_transl"][[pose] * 2], image_size=64)
    cached = cache.keyframes(0, [pose * 4 + v for v in views])
    assert torch.allclose(frames.skinning, cached.skinning, atol=1e-5)
    assert torch.allclose(frames.intrinsics, cached.intrinsics) and torch.allclose(frames.rotation, cached.rotation)
    assert torch.allclose(frames.rgb, cached.rgb, atol=1 / 255 + 1e-6)
    depth_differs = (frames.body_depth - cached.body_depth).abs() > 1e-3
    assert depth_differs.float().mean() < 0.002 and (frames.body_depth > 0).sum() > 200
    with pytest.raises(ValueError, match="one camera"):
        make_keyframes(None, body, item["rgb"][pose, views], cameras[:1], item["smplx_global_orient"][[pose] * 2],
                       item["smplx_body_pose"][[pose] * 2], item["smplx_transl"][[pose] * 2], image_size=64)
