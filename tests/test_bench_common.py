"""cha_bench.common: the table every benchmark prints, the result cache keyed by its inputs, the
optional-data message, and PNGs written through the one headless backend."""
from __future__ import annotations

import ast
from dataclasses import asdict, dataclass

import numpy as np
import pytest

from cha_bench.common import (REPO_ROOT, SAMBA_DIR, Column, ResultCache, digest, format_table, missing_data,
                              nan_if_missing, saved_figure)


@dataclass
class Setting:
    tolerance: float
    iterations: int


def test_table_aligns_formats_and_widens_columns():
    rows = [{"method": "ours", "eps_g": 1.2345, "ms": 12.0}, {"method": "a much longer method", "eps_g": None}]
    columns = [Column("method", "method", width=8, align="<"), Column("eps_g mm", "eps_g", ".2f", 9),
               Column("ms", nan_if_missing("ms"), ".1f", 6)]
    lines = format_table(columns, rows, title="Table I").split("\n")
    assert lines[0] == "Table I"
    # the method column widens to its longest cell (20), the others keep their widths 9 and 6
    assert lines[1] == "method".ljust(20) + " " + "eps_g mm".rjust(9) + " " + "ms".rjust(6)
    assert lines[2] == "-" * len(lines[1])
    assert lines[3] == "ours".ljust(20) + " " + "1.23".rjust(9) + " " + "12.0".rjust(6)
    assert lines[4] == "a much longer method" + " " + "-".rjust(9) + " " + "nan".rjust(6)


def test_table_reads_lists_attributes_and_functions():
    rows = [Setting(0.3, 30), Setting(0.1, 10)]
    table = format_table([Column("tol", "tolerance", ".1f"), Column("its", "iterations", "d", 4),
                          Column("its/tol", lambda row: row.iterations / row.tolerance, ".0f")],
                         rows, rule=False, separator="  ")
    assert table.split("\n") == ["tol   its  its/tol", "0.3    30      100", "0.1    10      100"]
    assert format_table([Column("a", 0), Column("b", 1, ".0%")], [["x", 0.25]], rule=False) == "a   b\nx 25%"


def test_digest_changes_with_every_input():
    vertices = np.zeros((4, 3))
    key = digest(vertices, asdict(Setting(0.3, 30)), "tshirt")
    assert key == digest(vertices.copy(), asdict(Setting(0.3, 30)), "tshirt") and len(key) == 20
    moved = vertices.copy()
    moved[2, 1] = 1e-9
    assert len({key, digest(moved, asdict(Setting(0.3, 30)), "tshirt"), digest(vertices, asdict(Setting(0.3, 31)),
                                                                                "tshirt")}) == 3


def test_result_cache_stores_on_disk_and_in_memory(tmp_path):
    calls = []

    def rollout() -> dict:
        calls.append(1)
        return {"positions": np.arange(6.0).reshape(2, 3), "ms": 4.5}

    parts = (np.ones(3), asdict(Setting(0.3, 30)))
    first = ResultCache(tmp_path)
    assert first.get("reference", parts, rollout, store="npz")["ms"] == 4.5
    again = ResultCache(tmp_path)  # a later run finds the file
    stored = again.get("reference", parts, rollout, store="npz")
    assert len(calls) == 1 and float(stored["ms"]) == 4.5 and np.array_equal(stored["positions"], rollout()["positions"])
    assert (first.misses, again.hits) == (1, 1) and len(list(tmp_path.glob("reference_*.npz"))) == 1
    assert again.lookup("reference", (np.ones(3), asdict(Setting(0.3, 31))), store="npz") is None

    ResultCache(tmp_path).store("model", parts, {"weights": [1.0, 2.0]})
    assert ResultCache(tmp_path).lookup("model", parts) == {"weights": [1.0, 2.0]}

    memory = ResultCache(in_memory=True)
    value = memory.get("normals", ("subject", (0, 1)), lambda: object())
    assert memory.get("normals", ("subject", (0, 1)), lambda: object()) is value and memory.misses == 1
    nowhere = ResultCache()
    nowhere.get("normals", ("subject", (0, 1)), rollout)
    nowhere.get("normals", ("subject", (0, 1)), rollout)
    assert nowhere.misses == 2
    with pytest.raises(ValueError, match="store"):
        memory.lookup("reference", parts, store="json")


def test_missing_data_names_the_path_and_the_shared_folder():
    message = missing_data(SAMBA_DIR, "samba rows")
    assert str(SAMBA_DIR) in message and "../shared/data" in message and message.startswith("samba rows skipped")
    assert SAMBA_DIR == REPO_ROOT.parent / "shared" / "data" / "vlasic_samba"
    assert (REPO_ROOT / "cha_bench" / "common.py").is_file()


def test_saved_figure_writes_the_png_and_closes_it(tmp_path):
    from cha_core.plotting import pyplot

    path = tmp_path / "plots" / "line.png"
    with saved_figure(path, 1, 2, figsize=(4, 2)) as (_, axes):
        axes[0].plot([0, 1], [1, 0])
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and not pyplot().get_fignums()
    with pytest.raises(RuntimeError), saved_figure(tmp_path / "failed.png") as (_, axis):
        raise RuntimeError("plot failed")
    assert not (tmp_path / "failed.png").exists() and not pyplot().get_fignums()


def test_benchmarks_leave_the_matplotlib_backend_to_cha_core_plotting():
    choosing = []
    for path in (REPO_ROOT / "cha_bench").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "use"
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "matplotlib"):
                choosing.append(path.relative_to(REPO_ROOT).as_posix())
    assert choosing == []
