"""2D clothing segmentation: network, crops, augmentation, metrics, a few training steps, the shipped model."""

import numpy as np
import pytest
import torch


from cha_core.metrics.segmentation import confusion_matrix, segmentation_scores
from cha_core.separation.seg_augment import AugmentConfig, augment_batch
from cha_core.separation.seg_dataset import load_seg_images, split_by_subject
from cha_core.separation.seg_model import CLASS_COUNT, SegmentationNet, SegmentationNetConfig
from cha_core.separation.seg_train import SegTrainConfig, SegTrainer, class_weights
from cha_core.separation.segmentation import DEFAULT_WEIGHTS, Segmenter
from cha_ros.train_seg_cli import main
from cha_core.data.sets import FrameSetConfig, generate_frame_set


@pytest.fixture(scope="module")
def seg_set(tmp_path_factory):
    """A real (tiny) seg set: 2 subjects x (A-pose + 1 clip pose) x 3 views at 96 px."""
    directory = tmp_path_factory.mktemp("data")
    generate_frame_set("seg", FrameSetConfig(subjects=2, views=3, poses=1, resolution=96, seed=777), directory,
                       progress=False)
    return directory / "seg"


def test_network_shapes_and_size():
    torch.manual_seed(0)
    model = SegmentationNet(SegmentationNetConfig(input_size=64, base_channels=8, levels=3))
    logits = model(torch.rand(2, 3, 64, 64))
    assert logits.shape == (2, CLASS_COUNT, 64, 64)
    default = SegmentationNet()
    assert sum(p.numel() for p in default.parameters()) * 4 < 5e6  # < 5 MB of float32 weights
    with pytest.raises(ValueError):
        SegmentationNetConfig(input_size=100, levels=4).validate()
    with pytest.raises(ValueError):
        model(torch.rand(2, 4, 64, 64))


def test_predict_maps_crop_back_to_the_image():
    """A network that copies a colour channel into one class: the uncropped probabilities must land
    on the pixels of the box, with background outside it."""

    class RedIsSkin(torch.nn.Module):
        config = SegmentationNetConfig(input_size=32, base_channels=4, levels=2)

        def forward(self, images):
            logits = torch.zeros(images.shape[0], CLASS_COUNT, *images.shape[-2:])
            logits[:, 1] = 20.0 * (images[:, 0] - 0.5)
            return logits

    rgb = np.zeros((80, 120, 3), np.uint8)
    rgb[20:60, 40:70, 0] = 255
    probabilities = Segmenter(RedIsSkin(), crop_margin=1.5).predict(rgb, box=(40, 20, 69, 59))
    assert probabilities.shape == (CLASS_COUNT, 80, 120)
    np.testing.assert_allclose(probabilities.sum(axis=0), 1.0, atol=1e-5)
    predicted = probabilities.argmax(axis=0)
    assert (predicted[24:56, 44:66] == 1).all()
    assert (predicted[:, :20] == 0).all() and (predicted[:5] == 0).all()
    whole = Segmenter(RedIsSkin()).predict(rgb)
    np.testing.assert_allclose(Segmenter(RedIsSkin(), mirror=True).predict(rgb), whole, atol=1e-6)
    assert (whole.argmax(axis=0)[25:55, 45:65] == 1).all()
    with pytest.raises(ValueError):
        Segmenter(RedIsSkin()).predict(rgb.astype(np.float32))
    with pytest.raises(ValueError):
        Segmenter(RedIsSkin()).predict(rgb, box=(10, 10, float("nan"), 20))


def test_augmentation_keeps_labels_on_their_pixels():
    """Warped labels must stay aligned with the warped image: a red square labelled 1 on a black
    background stays red where the label is 1 (up to resampling at its border)."""
    rgb = np.zeros((4, 64, 64, 3), np.uint8)
    labels = np.zeros((4, 64, 64), np.uint8)
    rgb[:, 16:48, 16:48, 0] = 255
    labels[:, 16:48, 16:48] = 1
    config = AugmentConfig(background_probability=1.0, gain=(1, 1), gamma=(1, 1), saturation=(1, 1),
                           channel_gain=(1, 1), blur_probability=0.0, noise_std=(0, 0))
    images, target = augment_batch(rgb, labels, 32, config, torch.Generator().manual_seed(3))
    assert images.shape == (4, 3, 32, 32) and target.shape == (4, 32, 32)
    assert images.min() >= 0 and images.max() <= 1
    inside = target == 1
    assert inside.sum() > 100
    red, green = images[:, 0][inside], images[:, 1][inside]
    assert float((red > 0.6).float().mean()) > 0.9 and float(green.max()) < 0.05
    # the background was replaced by colour fields: not black any more
    assert float(images.permute(1, 0, 2, 3)[:, target == 0].mean()) > 0.05


def test_metrics_on_a_known_confusion():
    truth = np.array([0, 0, 1, 1, 1, 3, 3, 3])
    predicted = np.array([0, 1, 1, 1, 3, 3, 3, 3])
    confusion = confusion_matrix(predicted, truth)
    assert confusion.sum() == 8 and confusion[1, 3] == 1
    scores = segmentation_scores(confusion)
    # skin: TP 2, union 4 -> 0.5; upper garment: TP 3, union 4 -> 0.75 (background left out)
    assert scores["miou"] == pytest.approx((0.5 + 0.75) / 2)
    assert scores["macc"] == pytest.approx((2 / 3 + 1.0) / 2)
    assert scores["pixel_accuracy"] == pytest.approx(6 / 8)
    weights = class_weights(np.array([0] * 90 + [1] * 10))
    assert weights[1] > weights[0] and weights[[0, 1]].mean() == pytest.approx(1.0)


def test_seg_set_loads_with_every_class_of_the_data_engine(seg_set):
    images = load_seg_images(seg_set)
    assert images.rgb.shape == (12, 96, 96, 3) and images.labels.shape == (12, 96, 96)
    present = set(np.unique(images.labels).tolist())
    assert {0, 1, 2, 6} <= present  # background, skin, hair (scalp), shoes (feet)
    assert present & {3, 4, 5}      # garments
    train, validation = split_by_subject(images, 1)
    assert len(train.rgb) == 6 and len(validation.rgb) == 6
    assert set(train.subject) == {0} and set(validation.subject) == {1}


def test_a_few_training_steps_lower_the_loss(seg_set, one_torch_thread):
    images = load_seg_images(seg_set)
    trainer = SegTrainer(images, model_config=SegmentationNetConfig(input_size=48, base_channels=8, levels=3),
                         train_config=SegTrainConfig(steps=40, batch=6, learning_rate=5e-3, seed=1),
                         augment_config=AugmentConfig(zoom=(0.9, 1.1), rotation_deg=3.0, background_probability=0.5))
    fixed = augment_batch(images.rgb, images.labels, 48, trainer.augment_config, torch.Generator().manual_seed(9))

    def fixed_loss() -> float:
        trainer.model.eval()
        with torch.no_grad():
            return float(torch.nn.functional.cross_entropy(trainer.model(fixed[0]), fixed[1],
                                                           weight=trainer.weights))

    before = fixed_loss()
    losses = [trainer.train_step() for _ in range(40)]
    after = fixed_loss()
    assert np.isfinite(losses).all()
    assert after < 0.8 * before
    assert np.mean(losses[-5:]) < np.mean(losses[:5])


def test_train_command_resumes_and_ships(seg_set, tmp_path):
    common = ["--data", str(seg_set), "--out", str(tmp_path), "--input-size", "32", "--base-channels", "4",
              "--levels", "2", "--batch", "2", "--validation-subjects", "1", "--threads", "1", "--no-progress"]
    assert main(common + ["--steps", "3"]) == 0
    state = torch.load(tmp_path / "segmentation.pt", weights_only=False)
    assert state["step"] == 3 and len(state["history"]) == 3
    assert main(common + ["--steps", "5", "--resume", "--ship", str(tmp_path / "ship.pt")]) == 0
    state = torch.load(tmp_path / "segmentation.pt", weights_only=False)
    assert state["step"] == 5 and [entry["step"] for entry in state["history"]] == [1, 2, 3, 4, 5]
    shipped = torch.load(tmp_path / "ship.pt", weights_only=False)
    assert "optimizer" not in shipped and "cha data seg" in shipped["recipe"]["data_command"]
    assert "--resume" in shipped["recipe"]["train_command"]
    assert (tmp_path / "segmentation_loss.png").stat().st_size > 1000
    assert Segmenter.load(tmp_path / "ship.pt").predict(np.zeros((40, 40, 3), np.uint8)).shape == (CLASS_COUNT, 40, 40)


def test_shipped_model_segments_unseen_subjects(seg_set):
    """The shipped network on the test set's subjects (seed 777, not in its training set)."""
    segmenter = Segmenter.load()
    state = torch.load(DEFAULT_WEIGHTS, weights_only=False)
    assert DEFAULT_WEIGHTS.stat().st_size < 20e6 and "cha data seg" in state["recipe"]["data_command"]
    images = load_seg_images(seg_set)
    confusion = np.zeros((CLASS_COUNT, CLASS_COUNT), np.int64)
    for probabilities, truth in zip(segmenter.predict_batch(list(images.rgb)), images.labels):
        confusion += confusion_matrix(probabilities.argmax(axis=0), truth)
    scores = segmentation_scores(confusion)
    assert scores["pixel_accuracy"] > 0.85
    assert scores["iou"][0] > 0.9  # background
    assert scores["miou"] > 0.4
