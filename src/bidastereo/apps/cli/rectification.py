"""``bidastereo rectify``, and the calibration options it shares with ``predict``,
``predict-many`` and ``adapt`` (``--calibration``, ``--alpha``; ``docs/calibration.md``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ...errors import InputError, OutputExistsError
from ...geometry.calibration import calibration_paths


# --------------------------------------------------------------------------------- rectify
def calibration_files(files: list[str] | None) -> list[str]:
    """``--calibration``'s one file or pair of files (none: ``[]``), by the library's rule."""
    if files:
        calibration_paths(files)
    return files or []


def rectify(arguments: argparse.Namespace) -> int:
    """``bidastereo rectify``: the rectified frames (``OUT/left``, ``OUT/right``, PNG, named as the
    outputs of ``predict``) and the rectified rig's calibration (``OUT/calibration.yml``)."""
    from ...geometry.calibration import write_calibration
    from ...io import open_stereo, write_rgb_png

    files = calibration_files(arguments.calibration)
    reader = open_stereo(
        arguments.left, arguments.right, calibration=files, alpha=arguments.alpha
    )
    out = Path(arguments.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out '{out}' is a file, not a folder")
    present = [path for path in (out / "calibration.yml",) if path.exists()]
    present += [path for side in ("left", "right") if (out / side).is_dir() for path in sorted((out / side).iterdir())]
    if present and not arguments.overwrite:
        raise OutputExistsError(
            f"'{out}' holds outputs of an earlier run ({len(present)} files, e.g. '{present[0]}'); pass --overwrite "
            "to replace them"
        )
    for side in ("left", "right"):
        (out / side).mkdir(parents=True, exist_ok=True)
    count = 0
    for index, (left, right) in enumerate(reader):
        name = reader.frame_name(index)
        write_rgb_png(out / "left" / f"{name}.png", left, overwrite=arguments.overwrite)
        write_rgb_png(out / "right" / f"{name}.png", right, overwrite=arguments.overwrite)
        count += 1
    rectified = reader.rectification.calibration
    write_calibration(out / "calibration.yml", rectified, overwrite=arguments.overwrite)
    geometry = reader.rectification.geometry
    print(
        f"wrote {count} rectified pairs and calibration.yml in '{out}' (rectified focal length {geometry.focal_px:.2f} "
        f"px, baseline {geometry.baseline:.4g} {geometry.unit or '(the unit of T)'})"
    )
    return 0


def add_rectification_options(run: argparse.ArgumentParser, *, required: bool = False) -> None:
    """``--calibration`` and ``--alpha`` (``predict``, ``predict-many``, ``rectify``)."""
    run.add_argument(
        "--calibration", nargs="+", metavar="FILE", required=required,
        help="rectify with this calibration: OpenCV YAML/XML/JSON (or intrinsics.yml extrinsics.yml), Kalibr "
        "camchain.yaml, ROS left.yaml right.yaml, Middlebury calib.txt (docs/calibration.md); after the inputs",
    )
    run.add_argument(
        "--alpha", type=float, default=0.0,
        help="OpenCV's free scaling of the rectified frames: 0 valid pixels only (default), 1 all pixels, -1 OpenCV's default",
    )


def add_rectify_arguments(run: argparse.ArgumentParser) -> None:
    """The options of ``rectify``."""
    run.add_argument("left", help="left frame folder, left video, or a side-by-side video")
    run.add_argument("right", nargs="?", help="right frame folder or right video (none for side-by-side)")
    run.add_argument("--out", required=True, metavar="DIR", help="output folder: left/, right/, calibration.yml")
    add_rectification_options(run, required=True)
    run.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    run.set_defaults(command=rectify)
