"""Pictures from saved evaluation artefacts: a still frame of an episode video, and the map figure of a PLY.

    python recipes/visuals.py still runs/evaluate/<time>/videos/ae_td3_rigid.mp4 docs/figures/episode_frame.png --frame 60
    python recipes/visuals.py map runs/evaluate/<time>/videos/ae_td3_rigid_map.ply docs/figures/map_figure.png

The videos and ``*_map.ply`` files come from ``recipes/evaluate.py`` (``videos/``) or ``make pilot``
(``runs/pilot/``); docs/visuals.md names the commands behind the README's pictures.
"""
from __future__ import annotations

import argparse
from pathlib import Path


def main(argv: list[str] | None = None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    st = sub.add_parser("still", help="one frame of an episode video as PNG")
    st.add_argument("video", type=Path)
    st.add_argument("out", type=Path)
    st.add_argument("--frame", type=int, default=None, help="frame index (default: the middle one; -1 the last)")
    mp = sub.add_parser("map", help="the Gaussians of a 3DGS PLY as ellipses coloured by class")
    mp.add_argument("ply", type=Path)
    mp.add_argument("out", type=Path)
    mp.add_argument("--views", nargs="+", default=["top", "front"], help="top, front and/or side")
    mp.add_argument("--title", default=None)
    mp.add_argument("--dpi", type=int, default=120)
    args = ap.parse_args(argv)
    if args.cmd == "still":
        from pushavoid_trl.evaluation.video import save_still

        out = save_still(args.video, args.out, args.frame)
    else:
        from pushavoid_trl.evaluation.figures import map_figure
        from pushavoid_trl.gaussians import read_ply

        out = map_figure(read_ply(args.ply), args.out, views=args.views, title=args.title, dpi=args.dpi)
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
