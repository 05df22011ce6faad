"""Reference masks of green-screen footage: chroma key, garment colour clusters, IoU."""
import numpy as np
import pytest

from cha_core.metrics.masks import chroma_key_mask, garment_masks, largest_component, mask_iou


def green_screen_person(seed: int = 0):
    """A 160x120 frame: a noisy, shaded green screen and a 'person' (head, navy top, dark legs)."""
    rng = np.random.default_rng(seed)
    height, width = 160, 120
    rows = np.arange(height)[:, None] / height
    image = np.zeros((height, width, 3))
    image[...] = np.array([50.0, 140.0, 60.0]) * (0.7 + 0.4 * rows[..., None])
    person = np.zeros((height, width), bool)
    top = np.zeros_like(person)
    bottom = np.zeros_like(person)
    yy, xx = np.mgrid[:height, :width]
    head = (yy - 26) ** 2 + (xx - 60) ** 2 < 10 ** 2
    top[35:85, 38:82] = True
    bottom[85:150, 40:56] = True
    bottom[85:150, 64:80] = True
    person = head | top | bottom
    image[head] = (200, 160, 130)
    image[top] = (35, 40, 80)
    image[bottom] = (25, 25, 25)
    image += rng.normal(0.0, 4.0, image.shape)
    return image.clip(0, 255).astype(np.uint8), person, top, bottom


def test_chroma_key_recovers_the_person_and_ignores_screen_noise():
    image, person, _, _ = green_screen_person()
    image[5, 5] = (20, 20, 20)  # a dark speck on the screen is not the person
    mask = chroma_key_mask(image)
    assert mask_iou(mask, person) > 0.97
    assert not mask[5, 5]


def test_garment_clusters_split_top_from_bottom():
    image, person, top, bottom = green_screen_person(1)
    found_top, found_bottom = garment_masks(image, person)
    assert mask_iou(found_top, top) > 0.9 and mask_iou(found_bottom, bottom) > 0.9
    assert not np.any(found_top & found_bottom)


def test_mask_iou_and_bad_input():
    a = np.zeros((4, 4), bool)
    b = a.copy()
    a[:2], b[1:3] = True, True
    assert mask_iou(a, b) == pytest.approx(4 / 12)
    assert mask_iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == 1.0
    with pytest.raises(ValueError, match="differ in shape"):
        mask_iou(a, np.zeros((3, 3), bool))
    with pytest.raises(ValueError, match="uint8 RGB"):
        chroma_key_mask(np.zeros((8, 8), np.uint8))
    labels = np.zeros((5, 5), bool)
    labels[0, 0] = labels[2:5, 2:5] = True
    assert np.count_nonzero(largest_component(labels)) == 9


def test_a_top_and_bottom_of_one_colour_are_split_into_stacked_parts():
    image, person, top, bottom = green_screen_person(2)
    rng = np.random.default_rng(5)
    same = np.array([30.0, 32.0, 45.0]) + rng.normal(0.0, 4.0, (np.count_nonzero(top | bottom), 3))
    image[top | bottom] = same.clip(0, 255).astype(np.uint8)
    found_top, found_bottom = garment_masks(image, person)
    assert mask_iou(found_top, top) > 0.75 and mask_iou(found_bottom, bottom) > 0.75
