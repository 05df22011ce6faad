"""What every benchmark shares: the repository paths and the optional evaluation data beside it,
one text-table formatter, PNG figures on the headless backend and a cache of slow results keyed
by a digest of everything they depend on.

    print(format_table([Column("method", "method", width=20, align="<"),
                        Column("eps_g mm", "eps_g", ".2f", 9)], rows, title="Table I"))
    with saved_figure(out / "plot.png", 1, 2, figsize=(12, 5)) as (figure, axes):
        axes[0].plot(...)
    cache = ResultCache(out / "cache")
    state = cache.get("snug", (rest_vertices, asdict(config)), train)
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from cha_core.plotting import saved_figure

__all__ = ["REPO_ROOT", "SAMBA_DIR", "SHARED_DATA", "Column", "ResultCache", "digest", "format_table", "missing_data",
           "nan_if_missing", "saved_figure"]

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
"""Optional evaluation data (real scans, mocap) beside the repository: ../shared/data."""
SAMBA_DIR = SHARED_DATA / "vlasic_samba"
"""The Vlasic samba meshes (mesh_NNNN.obj): a real dress for the recon and recovery benches."""


def missing_data(path: Path, what: str) -> str:
    """The line a benchmark prints when the optional data it would read is absent."""
    return f"{what} skipped: optional data not found at {path} (../shared/data beside the repository)"


# ---------------------------------------------------------------- tables

@dataclass(frozen=True)
class Column:
    """One column of a text table.

    header: its title; value: where a row's cell comes from (a key of a dict row, an index of a
    list row, an attribute of any other row, or a function of the row); number: a format spec
    for the value ('.2f', 'd', '.0%'; '' for str()); width: the least width (the header's and the
    widest cell's win); align: '<' or '>'; missing: the cell of a None value (or a missing key).
    """

    header: str
    value: str | int | Callable[[Any], Any]
    number: str = ""
    width: int = 0
    align: str = ">"
    missing: str = "-"

    def cell(self, row) -> str:
        if callable(self.value):
            value = self.value(row)
        elif isinstance(row, Mapping):
            value = row.get(self.value)
        elif isinstance(self.value, int):
            value = row[self.value]
        else:
            value = getattr(row, self.value)
        if value is None:
            return self.missing
        return format(value, self.number) if self.number else str(value)


def format_table(columns: list[Column], rows: Iterable, title: str | None = None, rule: bool = True,
                 separator: str = " ") -> str:
    """Rows under a header line, each column as wide as its widest cell (at least Column.width),
    joined by `separator`; `rule` puts a line of dashes under the header, `title` a line above it."""
    cells = [[column.cell(row) for column in columns] for row in rows]
    widths = [max(column.width, len(column.header), *(len(line[index]) for line in cells))
              for index, column in enumerate(columns)]

    def line(texts: list[str]) -> str:
        return separator.join(f"{text:{column.align}{width}}"
                              for text, column, width in zip(texts, columns, widths)).rstrip()

    header = line([column.header for column in columns])
    lines = ([title] if title is not None else []) + [header] + (["-" * len(header)] if rule else [])
    return "\n".join(lines + [line(texts) for texts in cells])


def nan_if_missing(key: str) -> Callable[[Mapping], float]:
    """A Column value: row[key], nan where the row has no such key (a result not measured in this run)."""
    return lambda row: row.get(key, math.nan)


# ---------------------------------------------------------------- result cache

def digest(*parts) -> str:
    """A stable 20-hex-digit key of the parts: arrays by their bytes, everything else by repr()
    (dataclass configs through asdict(), so a changed field changes the key)."""
    hasher = hashlib.sha256()
    for part in parts:
        hasher.update(np.ascontiguousarray(part).tobytes() if isinstance(part, np.ndarray) else repr(part).encode())
    return hasher.hexdigest()[:20]


class ResultCache:
    """Results of slow runs (reference rollouts, short trainings, network predictions) keyed by
    `kind` and a digest of every input and setting they depend on.

    folder: where they are kept between runs (`kind_digest.npz` for a dict of arrays,
    `kind_digest.pt` for anything torch.save stores); None: not on disk. in_memory: also kept for
    the rest of this run (results that do not survive a process, e.g. tensors of a run's subjects).
    hits / misses count the lookups that found a result and those that did not.
    """

    def __init__(self, folder: Path | None = None, in_memory: bool = False):
        self.folder = None if folder is None else Path(folder)
        if self.folder is not None:
            self.folder.mkdir(parents=True, exist_ok=True)
        self.memory: dict[tuple[str, str], Any] | None = {} if in_memory else None
        self.hits = self.misses = 0

    def _path(self, kind: str, key: str, store: str) -> Path | None:
        if store not in ("npz", "pt"):
            raise ValueError(f"store must be 'npz' or 'pt', got {store!r}")
        return None if self.folder is None else self.folder / f"{kind}_{key}.{store}"

    def lookup(self, kind: str, parts: tuple, store: str = "pt"):
        """The stored result of (kind, parts), or None."""
        key = digest(*parts)
        if self.memory is not None and (kind, key) in self.memory:
            self.hits += 1
            return self.memory[(kind, key)]
        path = self._path(kind, key, store)
        if path is None or not path.exists():
            self.misses += 1
            return None
        self.hits += 1
        if store == "npz":
            with np.load(path) as stored:
                value = {name: stored[name] for name in stored.files}
        else:
            import torch

            value = torch.load(path, map_location="cpu", weights_only=False)
        if self.memory is not None:
            self.memory[(kind, key)] = value
        return value

    def store(self, kind: str, parts: tuple, value, store: str = "pt") -> None:
        """Keep a result of (kind, parts); store 'npz' takes a dict of arrays."""
        key = digest(*parts)
        if self.memory is not None:
            self.memory[(kind, key)] = value
        path = self._path(kind, key, store)
        if path is None:
            return
        if store == "npz":
            np.savez(path, **value)
        else:
            import torch

            torch.save(value, path)

    def get(self, kind: str, parts: tuple, compute: Callable[[], Any], store: str = "pt"):
        """The stored result of (kind, parts), or compute() and keep it."""
        value = self.lookup(kind, parts, store)
        if value is None:
            value = compute()
            self.store(kind, parts, value, store)
        return value
