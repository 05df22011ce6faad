"""Contact sheet of recon-style samples: per subject the A-pose, a posed view from two sides,
the label map and the normal map (matplotlib Agg PNG)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.patches import Patch

from cha_core.plotting import pyplot
from cha_core.render import SEMANTIC_CLASSES, normal_to_color
from cha_core.data.frames import FRAME_CHANNELS, render_subject, sample_poses
from cha_core.data.loaders import ReconDataset
from cha_core.data.sets import item_seed
from cha_core.data.storage import INDEX_NAME

LABEL_COLORS = np.array([[0, 0, 0], [230, 190, 160], [90, 50, 20], [220, 60, 60], [60, 90, 220],
                         [170, 60, 200], [240, 200, 40]], np.uint8)
"""RGB of each SEMANTIC_CLASSES id in label images."""


def label_image(labels: np.ndarray) -> np.ndarray:
    """(H, W) class ids -> (H, W, 3) uint8 colours."""
    return LABEL_COLORS[np.clip(labels, 0, len(LABEL_COLORS) - 1)]


def write_contact_sheet(path: str | Path, samples: list[dict], titles: list[str]) -> Path:
    """Write the sheet: one row per sample.

    Each sample holds rgb (P, N, H, W, 3), labels (P, N, H, W), mask (P, N, H, W) and
    optionally normal (P, N, H, W, 3); pose 0 is the A-pose, the last pose is shown posed.
    """
    plt = pyplot()
    if len(samples) != len(titles) or not samples:
        raise ValueError("need one title per sample and at least one sample")
    columns = ["A-pose", "posed", "posed, opposite view", "labels", "normals"]
    figure, axes = plt.subplots(len(samples), len(columns), figsize=(2.4 * len(columns), 2.6 * len(samples)),
                                squeeze=False)
    for row, (sample, title) in enumerate(zip(samples, titles)):
        pose, views = sample["rgb"].shape[0] - 1, sample["rgb"].shape[1]
        opposite = views // 2
        panels = [sample["rgb"][0, 0], sample["rgb"][pose, 0], sample["rgb"][pose, opposite],
                  label_image(sample["labels"][pose, 0])]
        panels.append(normal_to_color(sample["normal"][pose, 0].astype(np.float32), sample["mask"][pose, 0])
                      if "normal" in sample else np.zeros_like(panels[0]))
        for column, image in enumerate(panels):
            axis = axes[row, column]
            axis.imshow(image)
            axis.set_xticks([])
            axis.set_yticks([])
            if row == 0:
                axis.set_title(columns[column], fontsize=9)
        axes[row, 0].set_ylabel(title, fontsize=8)
    handles = [Patch(color=LABEL_COLORS[i] / 255.0, label=name)
               for i, name in enumerate(SEMANTIC_CLASSES) if i > 0]
    figure.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8)
    figure.tight_layout(rect=(0, 0.04, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=90)
    plt.close(figure)
    return path


def preview_samples(data_dir: Path, subjects: int, seed: int, resolution: int) -> tuple[list[dict], list[str]]:
    """The first `subjects` recon items of data_dir/recon, or as many generated in memory."""
    recon_dir = data_dir / "recon"
    if (recon_dir / INDEX_NAME).is_file():
        dataset = ReconDataset(recon_dir)
        samples = [dataset[index] for index in range(min(subjects, len(dataset)))]
        return samples, [f"{s['meta']['subject_id']}\n{'+'.join(s['meta']['outfit'])}" for s in samples]
    from cha_core.body.anny_backend import AnnyBody
    from cha_core.data.subjects import make_subject
    from cha_core.render import Renderer

    anny, samples, titles = AnnyBody(), [], []
    with Renderer() as renderer:
        for index in range(subjects):
            subject_seed = item_seed(seed, "recon", index)
            subject = make_subject(subject_seed, f"preview-{index}", anny=anny)
            rng = np.random.default_rng([subject_seed, 1])
            samples.append(render_subject(renderer, subject, sample_poses(rng, subject, 1), 2, resolution, rng,
                                          FRAME_CHANNELS["recon"]))
            titles.append(f"{subject.subject_id}\n{'+'.join(subject.meta['outfit'])}")
    return samples, titles
