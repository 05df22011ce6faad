"""Files of the data sets: byte-reproducible compressed .npz and the JSON index.

np.savez_compressed stamps the current time into each zip entry, so two runs with the same
seed would differ in bytes; write_npz fixes the entry time so equal arrays give equal files.
"""
from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

FORMAT_VERSION = 1
INDEX_NAME = "index.json"
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def write_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Write arrays to a deflate-compressed .npz (readable by np.load), entries in sorted order."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
            info.compress_type = zipfile.ZIP_DEFLATED
            with archive.open(info, "w", force_zip64=True) as handle:
                np.lib.format.write_array(handle, np.asarray(arrays[name]), allow_pickle=False)
    return path


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """All arrays of an .npz file (decompressed)."""
    with np.load(path, allow_pickle=False) as data:
        return {name: data[name] for name in data.files}


def write_index(directory: str | Path, set_name: str, config: dict, items: list[dict]) -> Path:
    """index.json: set name, format version, the generation config and one entry per item."""
    path = Path(directory) / INDEX_NAME
    path.parent.mkdir(parents=True, exist_ok=True)
    content = {"set": set_name, "format_version": FORMAT_VERSION, "config": config, "items": items}
    path.write_text(json.dumps(content, indent=1, sort_keys=True))
    return path


def read_index(directory: str | Path, set_name: str) -> dict:
    """The index of a set directory; raises ValueError if it belongs to another set or version."""
    path = Path(directory) / INDEX_NAME
    if not path.is_file():
        raise FileNotFoundError(f"no {INDEX_NAME} in {directory} (generate it with `cha data {set_name}`)")
    content = json.loads(path.read_text())
    if content.get("set") != set_name:
        raise ValueError(f"{path} indexes a {content.get('set')!r} set, not {set_name!r}")
    if content.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path} has format version {content.get('format_version')}, "
                         f"this code reads {FORMAT_VERSION}")
    return content


def directory_bytes(directory: str | Path) -> int:
    """Total size of the files under a directory."""
    return sum(path.stat().st_size for path in Path(directory).rglob("*") if path.is_file())
