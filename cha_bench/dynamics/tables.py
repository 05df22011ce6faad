"""Scores and tables of `cha bench dynamics`: one Row per method and garment, the printed tables
and the two PNGs (accuracy vs cost with the speed test, the accuracy-vs-time Pareto front)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cha_bench.common import Column, format_table, nan_if_missing, saved_figure
from cha_bench.dynamics.cases import GarmentCase
from cha_bench.physics.sweep import SweepRow, score
from cha_core.metrics import signed_distances


@dataclass
class Row:
    """One method on one garment (lengths mm, energy J, collision % GAPS, time ms/frame)."""

    method: str
    garment: str
    vertices: int
    eps_g: float
    eps_e: float
    eps_c: float
    penetration: float
    ms: float
    extra: dict = field(default_factory=dict)


def score_rollout(case: GarmentCase, positions: np.ndarray, reference: np.ndarray, method: str, ms: float) -> Row:
    frames = min(len(positions), len(reference))
    scene = replace(case.scene, body_vertices=case.scene.body_vertices[:frames])
    scored: SweepRow = score(scene, positions[:frames], reference[:frames], method, "", ms)
    return Row(method, case.garment_type, scene.vertex_count, scored.chamfer_mm, scored.energy_j,
               scored.collision_rate, scored.penetration_mm, ms)


def mean_rows(rows: list[Row]) -> list[Row]:
    """One row per method: the mean over its garments (vertices summed, ms per garment averaged)."""
    means = []
    for method in dict.fromkeys(row.method for row in rows):
        group = [row for row in rows if row.method == method]
        means.append(Row(method, "mean", int(np.mean([row.vertices for row in group])),
                         *(float(np.mean([getattr(row, key) for row in group]))
                           for key in ("eps_g", "eps_e", "eps_c", "penetration", "ms"))))
    return means


def layer_crossing(outer: np.ndarray, inner: np.ndarray, inner_faces: np.ndarray, rows: np.ndarray) -> float:
    """% of outer-garment vertices `rows` (those over the inner garment) inside the inner garment,
    mean over frames 1..T−1 (outer, inner (T, V, 3))."""
    if len(rows) == 0:
        return float("nan")
    return float(np.mean([100.0 * np.mean(signed_distances(outer[t][rows], inner[t], inner_faces) < 0.0)
                          for t in range(1, len(outer))]))


ROW_COLUMNS = [Column("method", "method", width=34, align="<"), Column("garment", "garment", width=14, align="<"),
               Column("verts", "vertices", "d", 6), Column("eps_g mm", "eps_g", ".2f", 9),
               Column("eps_e J", "eps_e", ".4f", 9), Column("eps_c %", "eps_c", ".2f", 8),
               Column("pen mm", "penetration", ".2f", 7), Column("ms/frame", "ms", ".1f", 9)]


def format_rows(rows: list[Row], title: str, extra_columns: tuple[str, ...] = ()) -> str:
    """The table of Rows; extra_columns: keys of Row.extra (nan where a row has none)."""
    extras = [Column(name, lambda row, name=name: row.extra.get(name, math.nan), ".2f", 12) for name in extra_columns]
    return format_table(ROW_COLUMNS + extras, rows, title)


def format_speed(entries: list[dict], title: str) -> str:
    """The speed test: ms/frame of ours, ours + global optimisation and newton per garment vertex count."""
    return format_table([
        Column("verts", "vertices", "d", 6), Column("ours ms", "ours", ".1f", 8),
        Column("fps", lambda entry: 1000.0 / entry["ours"], ".1f", 6),
        Column("ours+global ms", "ours_global", ".1f", 15),
        Column("newton 1x5 ms", nan_if_missing("newton"), ".1f", 14),
        Column("newton/ours", lambda entry: entry.get("newton", math.nan) / entry["ours"], ".2f", 12),
        Column("eps_g ours", nan_if_missing("eps_g ours"), ".2f", 11),
        Column("eps_g +glob", nan_if_missing("eps_g ours_global"), ".2f", 12),
        Column("eps_g newton", nan_if_missing("eps_g newton"), ".2f", 13)], entries, title)


def format_sweep(points: list[dict], title: str) -> str:
    """The accuracy-vs-time points: knob, value, ε_g, ε_c, ε_e, ms/frame."""
    return format_table([
        Column("knob", "knob", width=24, align="<"), Column("value", "value", width=18, align="<"),
        Column("eps_g mm", "eps_g", ".2f", 9), Column("eps_c %", "eps_c", ".2f", 8),
        Column("eps_e J", "eps_e", ".4f", 9), Column("ms/frame", "ms", ".1f", 9)], points, title)


def plot_pareto(points: list[dict], path: Path, title: str) -> Path:
    with saved_figure(path, 1, 2, dpi=120, figsize=(12, 5)) as (figure, axes):
        families = list(dict.fromkeys(point["knob"] for point in points))
        for axis, metric, label in ((axes[0], "eps_g", "ε_g vs reference (mm)"), (axes[1], "eps_c", "ε_c GAPS (%)")):
            for index, family in enumerate(families):
                group = [point for point in points if point["knob"] == family]
                axis.scatter([p["ms"] for p in group], [p[metric] for p in group], color=f"C{index % 10}", label=family)
                for point in group:
                    axis.annotate(point["value"], (point["ms"], point[metric]), fontsize=7, xytext=(3, 3),
                                  textcoords="offset points")
            ordered = sorted(points, key=lambda point: point["ms"])
            front, best = [], float("inf")
            for point in ordered:
                if point[metric] < best:
                    front.append(point)
                    best = point[metric]
            axis.plot([p["ms"] for p in front], [p[metric] for p in front], "k--", linewidth=0.8, label="Pareto front")
            axis.set_xlabel("ms / frame (this machine)")
            axis.set_ylabel(label)
            axis.grid(True, alpha=0.3)
        axes[0].legend(fontsize=7)
        figure.suptitle(title, fontsize=9)
    return path


def plot_table(rows: list[Row], speed: list[dict], path: Path) -> Path:
    """ε_g vs ms per method (Table I means) and ms/frame vs vertices (speed test)."""
    with saved_figure(path, 1, 2, dpi=120, figsize=(12, 5)) as (figure, axes):
        for index, row in enumerate(mean_rows(rows)):
            axes[0].scatter(max(row.ms, 1e-2), max(row.eps_g, 1e-3), color=f"C{index % 10}", label=row.method)
        axes[0].set_xscale("log")
        axes[0].set_xlabel("ms / frame per garment")
        axes[0].set_ylabel("ε_g (mm), mean over garments")
        axes[0].set_title("Table I: accuracy vs cost", fontsize=9)
        axes[0].legend(fontsize=7)
        axes[0].grid(True, alpha=0.3)
        vertices = [entry["vertices"] for entry in speed]
        for key, label in (("ours", "ours"), ("ours_global", "ours + global opt"), ("newton", "newton Style3D 1×5")):
            values = [entry.get(key, float("nan")) for entry in speed]
            if any(np.isfinite(values)):
                axes[1].plot(vertices, values, "o-", label=label)
        axes[1].axhline(1000.0 / 30.0, color="k", linestyle=":", label="30 fps")
        axes[1].set_xscale("log")
        axes[1].set_yscale("log")
        axes[1].set_xlabel("garment vertices (T-shirt + pants)")
        axes[1].set_ylabel("ms / frame")
        axes[1].set_title("speed", fontsize=9)
        axes[1].legend(fontsize=7)
        axes[1].grid(True, which="both", alpha=0.3)
    return path