"""`cha edit`: list, material, resize and swap on avatar files; clear errors for bad names and files."""
from __future__ import annotations

import numpy as np
import pytest

from helpers import REPO
from cha_core.avatar import load_avatar
from cha_ros.cli import main as cha

DEMO_AVATAR = str(REPO / "bags" / "demo_avatar.npz")


def test_list_shows_garments_materials_and_fit(capsys):
    assert cha(["edit", "list", DEMO_AVATAR]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("avatar 'demo_subject' v1") and "2 garment(s)" in lines[0]
    pants = next(line for line in lines if line.startswith("pants")).split()
    assert pants[1:5] == ["pants", "0", "4326", "cotton"]
    assert 10.0 < float(pants[9]) < 40.0  # mean body distance in mm


def test_material_then_resize_then_swap_write_new_versions(tmp_path, capsys):
    silk = tmp_path / "silk.npz"
    assert cha(["edit", "material", DEMO_AVATAR, "--garment", "tshirt", "--preset", "silk",
                "--bending-stiffness", "1e-6", "--out", str(silk)]) == 0
    edited = load_avatar(silk)
    tshirt = edited.garments[1]
    assert edited.version == 2 and tshirt.material_preset == "custom"
    assert tshirt.density == pytest.approx(0.06) and tshirt.bending_stiffness == pytest.approx(1e-6)
    longer = tmp_path / "longer.npz"
    assert cha(["edit", "resize", str(silk), "--garment", "pants", "--looser", "0.005", "--longer", "0.03",
                "--out", str(longer)]) == 0
    resized = load_avatar(longer)
    assert resized.version == 3 and len(resized.garments[0].mesh.vertices) > 4326
    onto = tmp_path / "onto.npz"
    assert cha(["edit", "swap", "--from", str(silk), "--garment", "tshirt", "--onto", str(longer),
                "--out", str(onto), "--preview", str(tmp_path / "onto.png")]) == 0
    assert (tmp_path / "onto.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    swapped = load_avatar(onto)
    assert swapped.version == 4 and swapped.garments[1].bending_stiffness == pytest.approx(1e-6)
    np.testing.assert_array_equal(swapped.garments[1].mesh.faces, edited.garments[1].mesh.faces)
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize(("argv", "message"), [
    (["list", "missing.npz"], "cannot load missing.npz"),
    (["material", DEMO_AVATAR, "--garment", "scarf", "--preset", "silk"], "no garment 'scarf'"),
    (["material", DEMO_AVATAR, "--garment", "pants", "--density", "3"], "density=3.0 outside"),
    (["resize", DEMO_AVATAR, "--garment", "pants", "--longer", "0.8"], "longer_m must lie in"),
    (["swap", "--from", "nowhere.npz", "--garment", "tshirt", "--onto", DEMO_AVATAR], "cannot load nowhere.npz"),
])
def test_bad_names_and_files_exit_2_with_the_reason(tmp_path, capsys, argv, message):
    if argv[0] != "list":
        argv = argv + ["--out", str(tmp_path / "out.npz")]
    assert cha(["edit", *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out.npz").exists()
