"""`cha edit`: clothing editing on saved avatars (cha_core.editing.operations).

    cha edit list IN.npz
    cha edit swap --from A.npz --garment tshirt --onto B.npz --out C.npz
    cha edit resize IN.npz --garment pants --looser 0.01 --longer 0.05 --out OUT.npz
    cha edit material IN.npz --garment dress --preset silk [--density 0.1 ...] --out OUT.npz

Add --preview PNG to any of them for front and side views of the (resulting) outfit.

Lengths are metres. Each edit writes a new avatar file whose version is one above its input's.
"""
from __future__ import annotations

import argparse
import sys

from cha_core.avatar import save_avatar


def _parser() -> argparse.ArgumentParser:
    from cha_core.editing.operations import MATERIAL_PARAMETERS
    from cha_core.garments import MATERIAL_PRESETS

    parser = argparse.ArgumentParser(prog="cha edit", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    listing = commands.add_parser("list", help="garments, vertex counts, materials and fit of an avatar")
    listing.add_argument("avatar", help="avatar .npz")
    swap = commands.add_parser("swap", help="virtual try-on: put a garment of one avatar onto another")
    swap.add_argument("--from", dest="source", required=True, help="avatar .npz wearing the garment")
    swap.add_argument("--onto", required=True, help="avatar .npz to dress")
    swap.add_argument("--name", default=None, help="name of the garment on the result (default: its name)")
    resize = commands.add_parser("resize", help="looser/tighter, longer/shorter")
    resize.add_argument("avatar", help="avatar .npz")
    resize.add_argument("--looser", type=float, default=0.0,
                        help="m the cloth moves away from the body (negative: tighter)")
    resize.add_argument("--longer", type=float, default=0.0,
                        help="m the hem moves down along the body's vertical axis (negative: shorter)")
    material = commands.add_parser("material", help="change a garment's cloth material")
    material.add_argument("avatar", help="avatar .npz")
    material.add_argument("--preset", choices=sorted(MATERIAL_PRESETS), default=None)
    units = {"density": "kg/m^2", "lame_mu": "Pa", "lame_lambda": "Pa", "bending_stiffness": "N m",
             "thickness": "m"}
    for key in MATERIAL_PARAMETERS:
        material.add_argument(f"--{key.replace('_', '-')}", dest=key, type=float, default=None,
                              help=f"{key} in {units.get(key, 'SI units')} (HOOD range checked)")
    for sub in (swap, resize, material):
        sub.add_argument("--garment", required=True, help="garment name (or its type when unique)")
        sub.add_argument("--out", required=True, help="output avatar .npz")
    for sub in (listing, swap, resize, material):
        sub.add_argument("--preview", default=None, help="also write a PNG of the outfit on the body")
    return parser


def _print_list(avatar) -> None:
    from cha_core.editing.operations import describe_garments

    print(f"avatar {avatar.avatar_id!r} v{avatar.version}: body {len(avatar.body.vertices)} vertices, "
          f"{len(avatar.garments)} garment(s)")
    print(f"{'name':<14} {'type':<11} {'layer':>5} {'verts':>6} {'material':<9} {'density':>8} {'mu Pa':>8} "
          f"{'lambda Pa':>9} {'bend N m':>9} {'ease mm':>7} {'min mm':>6} {'hem m':>6}")
    for row in describe_garments(avatar):
        print(f"{row['name']:<14} {row['type']:<11} {row['layer']:>5} {row['vertices']:>6} {row['material']:<9} "
              f"{row['density']:>8.3f} {row['lame_mu']:>8.0f} {row['lame_lambda']:>9.0f} "
              f"{row['bending_stiffness']:>9.2e} {1e3 * row['mean_body_distance_m']:>7.1f} "
              f"{1e3 * row['min_body_distance_m']:>6.1f} {row['hem_height_m']:>6.3f}")


def _write_preview(avatar, path: str) -> None:
    from cha_core.garments.preview import write_garment_preview

    count = len(avatar.garments)
    outfits = [list(range(count))] + ([[index] for index in range(count)] if count > 1 else [])
    print(f"wrote {write_garment_preview(path, avatar, avatar.garments, outfits if count else None)}")


def main(argv: list[str] | None = None) -> int:
    from cha_core.editing.operations import MATERIAL_PARAMETERS, apply_edit
    from cha_ros.avatar_store import read_avatar_file

    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        if args.command == "list":
            avatar = read_avatar_file(args.avatar)
            _print_list(avatar)
            if args.preview:
                _write_preview(avatar, args.preview)
            return 0
        if args.command == "swap":
            avatar = read_avatar_file(args.onto)
            command = {"op": "swap", "garment": args.garment, "from": args.source, "name": args.name}
        elif args.command == "resize":
            avatar = read_avatar_file(args.avatar)
            command = {"op": "resize", "garment": args.garment, "looser_m": args.looser, "longer_m": args.longer}
        else:
            avatar = read_avatar_file(args.avatar)
            command = {"op": "material", "garment": args.garment, "preset": args.preset}
            command |= {key: getattr(args, key) for key in MATERIAL_PARAMETERS if getattr(args, key) is not None}
        command = {key: value for key, value in command.items() if value is not None}
        edited = apply_edit(avatar, command, load_source=read_avatar_file)
        path = save_avatar(edited, args.out)
    except (ValueError, OSError) as error:
        print(f"cha edit {args.command}: error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {path}: avatar {edited.avatar_id!r} v{edited.version}")
    _print_list(edited)
    if args.preview:
        _write_preview(edited, args.preview)
    return 0


if __name__ == "__main__":
    sys.exit(main())
