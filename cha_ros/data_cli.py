"""`cha data`: the synthetic sets (cha_core.data) and the embedded demo bag.

    cha data demo [--out bags/demo] [--avatar bags/demo_avatar.npz] [--seed S]
    cha data recon | seg | dynamics | preview ...   (see cha_core/data/cli.py)
"""
from __future__ import annotations


def main(argv: list[str]) -> int:
    if argv and argv[0] == "demo":
        from cha_ros.demo_bag import main as demo_main

        return demo_main(argv[1:])
    from cha_core.data.cli import main as data_main

    return data_main(argv)
