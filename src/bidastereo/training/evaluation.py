"""Scoring disparity files against ground truth, for ``bidastereo evaluate``.

A *sequence* is one folder of per-frame files. Prediction and ground-truth files are paired by
name: both folders are sorted naturally (``frame2`` before ``frame10``) and their stems must
be the same, in the same order, otherwise the error lists the first differences. A root folder
that holds no disparity files but subfolders is several sequences, paired by subfolder name.
A folder written by ``bidastereo predict`` counts as the sequence of its ``disparity/`` files.

Valid pixels: finite ground truth; for ``png16`` ground truth also non-zero (KITTI's "no
ground truth"); with masks, also zero in the mask (Sintel's occlusion convention).

Without ground truth, prediction folders are paired with their stereo frames instead (a frame
folder by the left images' stems, a video by order) and scored by the flow consistency and the
photometric error of :mod:`bidastereo.metrics`, reading one frame pair at a time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, ReadError, ShapeError
from ..io import StereoFrameFolders, StereoReader, natural_sort_key, open_stereo, read_disparity, read_sintel_occlusion
from ..io.frames import IMAGE_EXTENSIONS
from ..metrics import METRIC_NAMES, PixelScore, flow_consistency_from_frames, photometric_error, sequence_metrics

#: Formats of disparity files and the suffix of each.
FORMAT_SUFFIXES: dict[str, str] = {"npy": ".npy", "pfm": ".pfm", "png16": ".png", "sintel": ".png"}

#: The format assumed for a folder whose files all have one of these suffixes.
DEFAULT_FORMATS: dict[str, str] = {".npy": "npy", ".pfm": "pfm", ".png": "png16"}

#: Keys of the scores without ground truth, in table order, with their column titles.
FRAME_METRIC_COLUMNS: dict[str, str] = {
    "flow_consistency_mean": "consist",
    "flow_consistency_used": "used%",
    "photometric_mean": "photo",
    "photometric_used": "used%",
}


@dataclass(frozen=True)
class SequenceFiles:
    """The paired files of one sequence, in natural order of their names."""

    name: str
    predictions: list[Path]
    prediction_format: str
    ground_truths: list[Path]
    ground_truth_format: str
    masks: list[Path] | None = None


def find_sequences(
    predictions: Path,
    ground_truths: Path,
    masks: Path | None = None,
    *,
    prediction_format: str | None = None,
    ground_truth_format: str | None = None,
) -> list[SequenceFiles]:
    """Pair the sequences of the three roots, then the files of each (formats: ``None`` = from suffix)."""
    prediction_folders = sequence_folders(predictions, "predictions", predict_layout=True)
    truth_folders = sequence_folders(ground_truths, "ground truth", predict_layout=False)
    if (None in prediction_folders) != (None in truth_folders):
        raise InputError(
            f"predictions '{predictions}' and ground truth '{ground_truths}' differ in layout: one is a "
            "folder of files, the other a folder of sequence subfolders"
        )
    check_names_match(
        list(prediction_folders),
        list(truth_folders),
        f"predictions '{predictions}'",
        f"ground truth '{ground_truths}'",
    )
    sequences = []
    for key, prediction_folder in prediction_folders.items():
        truth_folder = truth_folders[key]
        found_prediction_format, prediction_files = disparity_files(
            prediction_folder, prediction_format, "prediction_format", "--pred-format"
        )
        found_truth_format, truth_files = disparity_files(
            truth_folder, ground_truth_format, "ground_truth_format", "--gt-format"
        )
        truth_names = [path.stem for path in truth_files]
        check_names_match(
            [path.stem for path in prediction_files],
            truth_names,
            f"predictions '{prediction_folder}'",
            f"ground truth '{truth_folder}'",
        )
        mask_files = None
        if masks is not None:
            mask_folder = masks if key is None else masks / key
            _, mask_files = disparity_files(mask_folder, "png16", "masks", "--mask")
            check_names_match(
                truth_names,
                [path.stem for path in mask_files],
                f"ground truth '{truth_folder}'",
                f"masks '{mask_folder}'",
            )
        name = key if key is not None else ground_truths.resolve().name
        sequences.append(
            SequenceFiles(
                name, prediction_files, found_prediction_format, truth_files, found_truth_format, mask_files
            )
        )
    return sequences


def sequence_folders(root: Path, what: str, *, predict_layout: bool) -> dict[str | None, Path]:
    """``{None: folder}`` if ``root`` is one sequence, else ``{subfolder name: folder}``."""
    if not root.is_dir():
        raise ReadError(f"{what} folder '{root}' does not exist or is not a folder")

    def files_folder(folder: Path) -> Path | None:
        if holds_disparity_files(folder):
            return folder
        if predict_layout and holds_disparity_files(folder / "disparity"):
            return folder / "disparity"
        return None

    single = files_folder(root)
    if single is not None:
        return {None: single}
    children = sorted(
        (child for child in root.iterdir() if child.is_dir()), key=lambda child: natural_sort_key(child.name)
    )
    found = {child.name: folder for child in children if (folder := files_folder(child)) is not None}
    if not found:
        raise InputError(f"{what} folder '{root}' holds no .npy, .pfm or .png files, nor subfolders of them")
    return found


def holds_disparity_files(folder: Path) -> bool:
    """Whether ``folder`` exists and holds a visible file with a disparity suffix."""
    return folder.is_dir() and any(path.suffix.lower() in DEFAULT_FORMATS for path in _visible_files(folder))


def disparity_files(folder: Path, format_name: str | None, parameter: str, cli_option: str) -> tuple[str, list[Path]]:
    """The format (given, or told by the only suffix present) and the files of one folder.

    ``parameter`` names the argument that sets the format, and ``cli_option`` the command-line
    option, for error messages (the option as their ``cli_hint``).
    """
    if format_name is not None and format_name not in FORMAT_SUFFIXES:
        raise InputError(f"unknown disparity format {format_name!r}; choose from {', '.join(FORMAT_SUFFIXES)}")
    files = _visible_files(folder) if folder.is_dir() else []
    if format_name is None:
        suffixes = sorted({path.suffix.lower() for path in files} & set(DEFAULT_FORMATS))
        if len(suffixes) != 1:
            found = "files of " + ", ".join(suffixes) if suffixes else "no disparity files"
            raise InputError(f"cannot tell the format of '{folder}' ({found}); pass {parameter}", cli_hint=cli_option)
        format_name = DEFAULT_FORMATS[suffixes[0]]
    suffix = FORMAT_SUFFIXES[format_name]
    chosen = sorted(
        (path for path in files if path.suffix.lower() == suffix),
        key=lambda path: natural_sort_key(path.name),
    )
    if not chosen:
        raise InputError(
            f"'{folder}' holds no {suffix} files ({parameter}: {format_name})", cli_hint=f"{cli_option} {format_name}"
        )
    return format_name, chosen


def _visible_files(folder: Path) -> list[Path]:
    """The files of ``folder`` whose names do not start with a dot (temporary files do)."""
    return [path for path in folder.iterdir() if path.is_file() and not path.name.startswith(".")]


def check_names_match(
    first: Sequence[str | None], second: Sequence[str | None], first_label: str, second_label: str
) -> None:
    """Raise, listing the first differences, unless both hold the same names in the same order."""
    if list(first) == list(second):
        return
    only_first = [name for name in first if name not in set(second)][:5]
    only_second = [name for name in second if name not in set(first)][:5]
    raise InputError(
        f"{first_label} and {second_label} do not pair up by name ({len(first)} and {len(second)} entries); "
        f"only in the first: {only_first or 'none'}; only in the second: {only_second or 'none'}"
    )


def score_sequence(sequence: SequenceFiles, *, strict: bool = False) -> dict[str, float]:
    """:func:`~bidastereo.metrics.sequence_metrics` of one sequence's files."""
    predictions = read_maps(sequence.predictions, lambda path: read_disparity(path, sequence.prediction_format))
    truths = read_maps(sequence.ground_truths, lambda path: read_disparity(path, sequence.ground_truth_format))
    check_same_size(predictions, sequence.predictions[0], truths, sequence.ground_truths[0])
    valid = np.isfinite(truths)
    if sequence.ground_truth_format == "png16":
        valid &= truths > 0
    if sequence.masks is not None:
        excluded = read_maps(sequence.masks, read_sintel_occlusion)
        check_same_size(excluded, sequence.masks[0], truths, sequence.ground_truths[0])
        valid &= ~excluded
    return sequence_metrics(predictions, truths, valid, strict=strict)


def read_maps(paths: Sequence[Path], read: Callable[[Path], np.ndarray]) -> np.ndarray:
    """Read ``[H, W]`` maps of one size into ``[T, H, W]``; one of another size is named."""
    maps = [read(path) for path in paths]
    for path, values in zip(paths, maps):
        check_same_size(values[None], path, maps[0][None], paths[0])
    return np.stack(maps)


def check_same_size(first: np.ndarray, first_path: Path, second: np.ndarray, second_path: Path) -> None:
    """``[T, H, W]`` maps read from ``first_path``'s and ``second_path``'s folders must agree in size."""
    if first.shape[1:] != second.shape[1:]:
        raise ShapeError(
            f"'{first_path}' is {first.shape[1]}x{first.shape[2]} (HxW) but '{second_path}' is "
            f"{second.shape[1]}x{second.shape[2]}"
        )


def metrics_table(
    rows: Sequence[tuple[str, int, Mapping[str, float]]],
    columns: Mapping[str, str] | None = None,
    legend: str = "(epe, tepe: mean error in px; '>N': % of errors above N px)",
) -> str:
    """A plain-text table of ``(name, frames, metrics)`` rows, one column per key of ``columns``.

    ``columns`` maps metric keys to titles; by default the ground-truth metrics (EPE in px, bad
    pixels in percent).
    """
    if columns is None:
        columns = {
            name: name.replace("temp_epe", "tepe").replace("_mean", "").replace("_bad_", ">").removesuffix("px")
            for name in METRIC_NAMES
        }
    width = max(len("sequence"), *(len(name) for name, _, _ in rows))
    lines = [f"{'sequence':<{width}}  {'frames':>6}" + "".join(f"  {title:>8}" for title in columns.values())]
    for name, frames, metrics in rows:
        lines.append(f"{name:<{width}}  {frames:>6}" + "".join(f"  {metrics[key]:>8.3f}" for key in columns))
    lines.append(legend)
    return "\n".join(lines)


def json_numbers(metrics: Mapping[str, float]) -> dict[str, float | None]:
    """Metrics with NaN (no valid pixel) as ``None``, which JSON can hold."""
    return {key: None if math.isnan(value) else value for key, value in metrics.items()}


# --------------------------------------------------------------------------------- without ground truth
@dataclass(frozen=True)
class FrameSequence:
    """The stereo frames and the paired prediction files of one sequence without ground truth."""

    name: str
    frames: StereoReader
    frames_label: str
    predictions: list[Path]
    prediction_format: str


def find_frame_sequences(
    predictions: Path, left: Path, right: Path | None, *, prediction_format: str | None = None
) -> list[FrameSequence]:
    """Pair prediction folders with stereo inputs, then each folder's files with the frames.

    ``left``/``right`` are what :func:`~bidastereo.io.open_stereo` takes (two frame folders, two
    videos, one side-by-side video), or two roots of per-sequence frame subfolders, paired by
    name with the prediction subfolders. Frame folders pair with prediction files by the left
    images' stems; videos by order, and their frame counts must agree.
    """
    prediction_folders = sequence_folders(predictions, "predictions", predict_layout=True)
    inputs = stereo_inputs(left, right)
    if (None in prediction_folders) != (None in inputs):
        raise InputError(
            f"predictions '{predictions}' and frames '{left}' differ in layout: one is a single sequence, "
            "the other a folder of sequence subfolders"
        )
    check_names_match(list(prediction_folders), list(inputs), f"predictions '{predictions}'", f"frames '{left}'")
    sequences = []
    for key, folder in prediction_folders.items():
        found_format, files = disparity_files(folder, prediction_format, "prediction_format", "--pred-format")
        reader = open_stereo(*inputs[key])
        label = f"the stereo input '{inputs[key][0]}'"
        if isinstance(reader, StereoFrameFolders):
            stems = [path.stem for path in files]
            check_names_match(stems, reader.frame_names, f"predictions '{folder}'", f"left frames '{reader.left_dir}'")
        elif reader.frame_count is not None and reader.frame_count != len(files):
            raise InputError(f"{label} has {reader.frame_count} frames but predictions '{folder}' have {len(files)}")
        name = key if key is not None else predictions.resolve().name
        sequences.append(FrameSequence(name, reader, label, files, found_format))
    return sequences


def stereo_inputs(left: Path, right: Path | None) -> dict[str | None, tuple[Path, Path | None]]:
    """``{None: (left, right)}`` for one stereo input, else ``{name: (left/name, right/name)}``."""
    if not left.is_dir() or holds_images(left):
        return {None: (left, right)}
    left_names = image_subfolders(left)
    if not left_names:
        raise InputError(f"frames folder '{left}' holds no images, nor subfolders of them")
    if right is None or not right.is_dir():
        raise InputError(
            f"'{left}' holds sequence subfolders: pass the right views' folder too, with the same subfolders",
            cli_hint="--right FOLDER",
        )
    check_names_match(left_names, image_subfolders(right), f"left frames '{left}'", f"right frames '{right}'")
    return {name: (left / name, right / name) for name in left_names}


def holds_images(folder: Path) -> bool:
    """Whether ``folder`` holds a visible image file that the frame-folder reader reads."""
    return any(path.suffix.lower() in IMAGE_EXTENSIONS for path in _visible_files(folder))


def image_subfolders(root: Path) -> list[str]:
    """The names of the subfolders of ``root`` that hold images, in natural order."""
    names = [child.name for child in root.iterdir() if child.is_dir() and holds_images(child)]
    return sorted(names, key=natural_sort_key)


def score_frame_sequence(sequence: FrameSequence) -> dict[str, float]:
    """Flow consistency and photometric error of one sequence, reading one frame pair at a time.

    Returns the keys of :data:`FRAME_METRIC_COLUMNS`: the means (px, grey levels) and the
    percentages of pixels each could use. A one-frame sequence has no consistency (NaN).
    """
    consistency: list[PixelScore] = []
    photometric: list[PixelScore] = []
    previous: tuple[np.ndarray, np.ndarray] | None = None
    count = len(sequence.predictions)
    read = 0
    with closing(iter(sequence.frames)) as pairs:
        for left, right in pairs:
            if read == count:
                raise InputError(
                    f"{sequence.frames_label} has more frames than the {count} predictions in "
                    f"'{sequence.predictions[0].parent}'"
                )
            disparity = read_prediction(sequence.predictions[read], sequence.prediction_format, left, read, sequence)
            photometric.append(photometric_error(left[None], right[None], disparity[None]))
            if previous is not None:
                consistency.append(
                    flow_consistency_from_frames(np.stack((previous[0], left)), np.stack((previous[1], disparity)))
                )
            previous = (left, disparity)
            read += 1
    if read != count:
        raise InputError(
            f"{sequence.frames_label} has {read} frames but there are {count} predictions in "
            f"'{sequence.predictions[0].parent}'"
        )
    flow, photo = PixelScore.pooled(consistency), PixelScore.pooled(photometric)
    values = (flow.mean, 100 * flow.used_fraction, photo.mean, 100 * photo.used_fraction)
    return dict(zip(FRAME_METRIC_COLUMNS, values))


def read_prediction(path: Path, format_name: str, left: np.ndarray, index: int, sequence: FrameSequence) -> np.ndarray:
    """Prediction ``path``, which must be finite and of the size of its left frame ``left``."""
    disparity = read_disparity(path, format_name)
    if disparity.shape != left.shape[:2]:
        raise ShapeError(
            f"'{path}' is {disparity.shape[0]}x{disparity.shape[1]} (HxW) but frame {index} of "
            f"{sequence.frames_label} is {left.shape[0]}x{left.shape[1]}"
        )
    non_finite = int((~np.isfinite(disparity)).sum())
    if non_finite:
        raise InputError(f"'{path}' holds {non_finite} NaN or infinite values")
    return disparity
