"""Segmentation scores: confusion matrix, mIoU / mAcc / pixel accuracy (Table V)."""
from __future__ import annotations

import numpy as np

from cha_core.render import SEMANTIC_CLASSES


def confusion_matrix(predicted: np.ndarray, truth: np.ndarray, classes: int = len(SEMANTIC_CLASSES)) -> np.ndarray:
    """(classes, classes) int64 counts, rows = truth, columns = prediction."""
    predicted, truth = np.asarray(predicted).ravel(), np.asarray(truth).ravel()
    if predicted.shape != truth.shape:
        raise ValueError(f"predicted {predicted.shape} and truth {truth.shape} differ")
    return np.bincount(truth.astype(np.int64) * classes + predicted.astype(np.int64),
                       minlength=classes * classes).reshape(classes, classes)


def segmentation_scores(confusion: np.ndarray, include_background: bool = False) -> dict[str, float | list]:
    """mIoU and mAcc of a confusion matrix (rows truth).

    IoU per class over classes with a non-empty union, accuracy (recall) per class over classes
    present in the truth; background (class 0) is left out of both means unless asked for.
    Returns {"miou", "macc", "pixel_accuracy", "iou": per class (NaN where undefined), "acc"}.
    """
    confusion = np.asarray(confusion, np.float64)
    true_positive = np.diag(confusion)
    truth_count, predicted_count = confusion.sum(axis=1), confusion.sum(axis=0)
    union = truth_count + predicted_count - true_positive
    iou = np.divide(true_positive, union, out=np.full_like(union, np.nan), where=union > 0)
    accuracy = np.divide(true_positive, truth_count, out=np.full_like(union, np.nan), where=truth_count > 0)
    first = 0 if include_background else 1
    total = confusion.sum()
    return {"miou": float(np.nanmean(iou[first:])) if np.any(union[first:] > 0) else float("nan"),
            "macc": float(np.nanmean(accuracy[first:])) if np.any(truth_count[first:] > 0) else float("nan"),
            "pixel_accuracy": float(true_positive.sum() / total) if total > 0 else float("nan"),
            "iou": iou.tolist(), "acc": accuracy.tolist()}
