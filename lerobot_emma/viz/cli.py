"""`emma-viz`: look at a dataset episode's reasoning labels.

emma-viz episode  --dataset <root or repo id> --episode N --out overlay.mp4   (or a folder of PNGs)
emma-viz segments --dataset <root or repo id> --episode N --out plot.png
emma-viz rollout  --policy.path=<checkpoint> --env.type=simpler_bridge --env.task=... --output_dir=<dir>
                  (every `lerobot-eval` flag; `emma-viz rollout --help` lists them)
emma-viz lerobot  --repo-id <id> --root <folder> --episode-index N [--save 1 --output-dir <dir>]
                  (LeRobot's `lerobot-dataset-viz`, every flag, on datasets with language columns)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lerobot_emma.viz.episode import load_episode
from lerobot_emma.viz.overlay import contact_sheet, render_episode
from lerobot_emma.viz.plots import segment_plot
from lerobot_emma.viz.video import write_video


def _episode(args: argparse.Namespace) -> list[Path]:
    view = load_episode(args.dataset, args.episode, args.camera)
    frames = render_episode(view, args.size)
    out = Path(args.out)
    if out.suffix == ".mp4":
        written = [write_video(frames, out, args.fps)]
        sheet = out.with_name(f"{out.stem}_contact_sheet.png")
    else:
        out.mkdir(parents=True, exist_ok=True)
        written = []
        for t, frame in enumerate(frames):
            frame.save(out / f"frame_{t:04d}.png")
            written.append(out / f"frame_{t:04d}.png")
        sheet = out / "contact_sheet.png"
    contact_sheet(view).save(sheet)
    return [*written, sheet]


def _segments(args: argparse.Namespace) -> list[Path]:
    return [segment_plot(load_episode(args.dataset, args.episode, args.camera), Path(args.out))]


def parser() -> argparse.ArgumentParser:
    root = argparse.ArgumentParser(prog="emma-viz", description=__doc__.split("\n\n")[0])
    commands = root.add_subparsers(dest="command", required=True)
    for name, run, help_text in (
        ("episode", _episode, "overlay video (.mp4) or PNG frames (folder) + a contact sheet"),
        ("segments", _segments, "3-D path by segment + gripper/action timeline (PNG)"),
    ):
        command = commands.add_parser(name, help=help_text)
        command.add_argument(
            "--dataset", required=True, help="dataset folder (with meta/info.json) or Hub repo id"
        )
        command.add_argument("--episode", type=int, default=0, help="episode index (default 0)")
        command.add_argument("--out", required=True, help="output file (.mp4 / .png) or folder")
        command.add_argument("--camera", default="image_0", help="camera to draw on (default image_0)")
        command.set_defaults(run=run)
        if name == "episode":
            command.add_argument("--size", type=int, default=384, help="display size in px (default 384)")
            command.add_argument(
                "--fps", type=float, default=5.0, help="video frame rate (default 5, Bridge's)"
            )
    commands.add_parser(
        "rollout", help="rollout video with what the policy said at each step (takes lerobot-eval's flags)"
    )
    commands.add_parser("lerobot", help="LeRobot's rerun/foxglove viewer (takes lerobot-dataset-viz's flags)")
    return root


def _rollout(argv: list[str]) -> int:
    """`emma-viz rollout`: LeRobot's config parser (for `--policy.path`), so it reads `sys.argv` itself."""
    from lerobot.configs import parser as lerobot_parser
    from lerobot.utils.import_utils import register_third_party_plugins

    from lerobot_emma.viz.rollout import rollout_viz

    register_third_party_plugins()  # env plugins, as `lerobot-eval` does
    sys.argv = ["emma-viz rollout", *argv]
    summary = lerobot_parser.wrap()(rollout_viz)()
    print(f"wrote {summary} (and one rollout_episode<k>.mp4 per episode beside it)")
    return 0


def _lerobot_viewer(argv: list[str]) -> int:
    """`emma-viz lerobot`: LeRobot's `lerobot-dataset-viz`, whose frames leave out the language columns.

    LeRobot 0.6.1's viewer batches frames with torch's default collate, which cannot batch the LeRobot
    language rows that `lerobot-annotate` and our builder write (`None` fields, per-frame lists of
    varying length); it fails on any such dataset, and it draws none of those rows anyway.
    """
    from lerobot.scripts import lerobot_dataset_viz as viewer

    from lerobot_emma.viz.episode import WithoutLanguage

    viewer.LeRobotDataset = WithoutLanguage
    sys.argv = ["emma-viz lerobot", *argv]
    viewer.main()
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["rollout"]:
        return _rollout(argv[1:])
    if argv[:1] == ["lerobot"]:
        return _lerobot_viewer(argv[1:])
    args = parser().parse_args(argv)
    try:
        written = args.run(args)
    except ValueError as error:
        print(f"emma-viz: {error}", file=sys.stderr)
        return 2
    for path in written[-2:] if len(written) > 2 else written:
        print(f"wrote {path}")
    if len(written) > 2:
        print(f"(and {len(written) - 2} more files in {written[0].parent})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
