"""Scoring disparity files against ground truth, for ``bidastereo evaluate``.

A *sequence* is one folder of per-frame files. Prediction and ground-truth files are paired by
name: both folders are sorted naturally (``frame2`` before ``frame10``) and their stems must
be the same, in the same order, otherwise the error lists the first differences. A root folder
that holds no disparity files but subfolders is several sequences, paired by subfolder name.
A folder written by ``bidastereo predict`` counts as the sequence of its ``disparity/`` files.

Valid pixels: finite ground truth; for ``png16`` ground truth also non-zero (KITTI's "no
ground truth"); with masks, also zero in the mask (Sintel's occlusion convention).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError, ReadError, ShapeError
from .io import natural_sort_key, read_disparity, read_sintel_occlusion
from .metrics import METRIC_NAMES, sequence_metrics

#: Formats of disparity files and the suffix of each.
FORMAT_SUFFIXES: dict[str, str] = {"npy": ".npy", "pfm": ".pfm", "png16": ".png", "sintel": ".png"}

#: The format assumed for a folder whose files all have one of these suffixes.
DEFAULT_FORMATS: dict[str, str] = {".npy": "npy", ".pfm": "pfm", ".png": "png16"}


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
            prediction_folder, prediction_format, "--pred-format"
        )
        found_truth_format, truth_files = disparity_files(truth_folder, ground_truth_format, "--gt-format")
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
            _, mask_files = disparity_files(mask_folder, "png16", "--mask")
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


def disparity_files(folder: Path, format_name: str | None, option: str) -> tuple[str, list[Path]]:
    """The format (given, or told by the only suffix present) and the files of one folder.

    ``option`` names the command-line option that sets the format, for error messages.
    """
    if format_name is not None and format_name not in FORMAT_SUFFIXES:
        raise InputError(f"unknown disparity format {format_name!r}; choose from {', '.join(FORMAT_SUFFIXES)}")
    files = _visible_files(folder) if folder.is_dir() else []
    if format_name is None:
        suffixes = sorted({path.suffix.lower() for path in files} & set(DEFAULT_FORMATS))
        if len(suffixes) != 1:
            found = "files of " + ", ".join(suffixes) if suffixes else "no disparity files"
            raise InputError(f"cannot tell the format of '{folder}' ({found}); pass {option}")
        format_name = DEFAULT_FORMATS[suffixes[0]]
    suffix = FORMAT_SUFFIXES[format_name]
    chosen = sorted(
        (path for path in files if path.suffix.lower() == suffix),
        key=lambda path: natural_sort_key(path.name),
    )
    if not chosen:
        raise InputError(f"'{folder}' holds no {suffix} files ({option} {format_name})")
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


def metrics_table(rows: Sequence[tuple[str, int, Mapping[str, float]]]) -> str:
    """A plain-text table of ``(name, frames, metrics)`` rows: EPE in px, bad pixels in percent."""
    titles = [
        name.replace("temp_epe", "tepe").replace("_mean", "").replace("_bad_", ">").removesuffix("px")
        for name in METRIC_NAMES
    ]
    width = max(len("sequence"), *(len(name) for name, _, _ in rows))
    lines = [f"{'sequence':<{width}}  {'frames':>6}" + "".join(f"  {title:>8}" for title in titles)]
    for name, frames, metrics in rows:
        lines.append(f"{name:<{width}}  {frames:>6}" + "".join(f"  {metrics[key]:>8.3f}" for key in METRIC_NAMES))
    lines.append("(epe, tepe: mean error in px; '>N': % of errors above N px)")
    return "\n".join(lines)


def json_numbers(metrics: Mapping[str, float]) -> dict[str, float | None]:
    """Metrics with NaN (no valid pixel) as ``None``, which JSON can hold."""
    return {key: None if math.isnan(value) else value for key, value in metrics.items()}
