"""Two or more episode videos of the same episode (``recipes/evaluate.py --video``) side by side.

    python recipes/evaluate.py --conditions medium_maze/damping50x --arms frozen sandwich --episodes 1 --seeds 0 --video 1 --out runs/video
    python -m scripts.tools.side_by_side_videos runs/video/videos/medium_maze__damping50x/{frozen,sandwich}/seed0/ep0000.gif --out docs/medium_maze_damping50x.gif
"""
import argparse
from pathlib import Path

from PIL import Image, ImageSequence

from sandwich_rl.video import side_by_side, write_gif


def read_frames(path: Path) -> list[Image.Image]:
    with Image.open(path) as image:
        return [frame.convert("RGB") for frame in ImageSequence.Iterator(image)]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("videos", type=Path, nargs="+")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--fps", type=float, default=2.0)
    args = p.parse_args(argv)
    missing = [str(v) for v in args.videos if not v.is_file()]
    if missing:
        raise SystemExit(f"no such video: {missing}")
    path = write_gif(args.out, side_by_side(*(read_frames(v) for v in args.videos)), fps=args.fps)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
