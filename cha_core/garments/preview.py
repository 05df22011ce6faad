"""PNG preview of garments on the body (orthographic front view, flat-shaded, painter's order)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.collections import PolyCollection

from cha_core.avatar.model import Avatar, GarmentData
from cha_core.garments import geometry
from cha_core.garments.templates import GarmentBody
from cha_core.plotting import pyplot

_LIGHT = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])


def _draw(axis, parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]], frame: np.ndarray) -> None:
    """Draw meshes (vertices, faces, rgb) projected on the frame rows (right, up, towards viewer)."""
    polygons, colours, depths = [], [], []
    for vertices, faces, rgb in parts:
        view = vertices @ frame.T
        normals = geometry.face_normals(view, faces)
        shade = 0.35 + 0.65 * np.abs(normals @ _LIGHT)
        polygons.append(view[faces][:, :, :2])
        colours.append(shade[:, None] * rgb[None, :])
        depths.append(view[faces][:, :, 2].mean(axis=1))
    order = np.argsort(np.concatenate(depths))
    collection = PolyCollection(np.concatenate(polygons)[order], facecolors=np.concatenate(colours)[order],
                                edgecolors="none")
    axis.add_collection(collection)
    axis.autoscale_view()
    axis.set_aspect("equal")
    axis.axis("off")


def write_garment_preview(path: str | Path, body: Avatar | GarmentBody, garments: list[GarmentData],
                          outfits: list[list[int]] | None = None) -> Path:
    """Write a PNG with front and side views of each outfit (garment indices) on the body.

    outfits: groups of garment indices drawn together; default one panel per garment.
    """
    plt = pyplot()
    prepared = body if isinstance(body, GarmentBody) else GarmentBody.from_avatar(body)
    outfits = outfits or [[index] for index in range(len(garments))]
    front = np.stack([-prepared.lateral, prepared.up, prepared.forward])
    side = np.stack([prepared.forward, prepared.up, prepared.lateral])
    palette = plt.get_cmap("tab10")
    figure, axes = plt.subplots(2, len(outfits), figsize=(2.4 * len(outfits), 8), squeeze=False)
    for column, outfit in enumerate(outfits):
        parts = [(prepared.vertices, prepared.faces, np.array([0.75, 0.72, 0.7]))]
        for index in outfit:
            garment = garments[index]
            parts.append((garment.mesh.vertices.astype(np.float64), garment.mesh.faces,
                          np.asarray(palette(index % 10)[:3])))
        _draw(axes[0, column], parts, front)
        _draw(axes[1, column], parts, side)
        axes[0, column].set_title(" + ".join(garments[index].name for index in outfit), fontsize=9)
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path
