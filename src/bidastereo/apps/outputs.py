"""The files ``bidastereo predict`` writes for each frame, and the rules for existing ones.

Layout of the output folder (``NAME``: the left frame's stem for image folders,
``frame_000000``, ``frame_000001``, ... for videos)::

    OUT/predict.json              the settings that determine the values, for --resume
    OUT/disparity/NAME.npy        float32 [H, W] (--format npy, the default)
    OUT/disparity/NAME.png        16-bit PNG, disparity * 256 (--format png16)
    OUT/disparity/NAME.pfm        float32 PFM (--format pfm)
    OUT/depth/NAME.npy|.pfm       float32 depth (--depth; with --calibration: on the original left pixels)
    OUT/viz/NAME.png              colourised disparity (--viz png)
    OUT/viz.mp4                   the same as a video (--viz mp4)
    OUT/pointcloud/NAME.ply       coloured point cloud (--ply FRAMES; with --calibration: original left camera)

Every file is written under a temporary name and renamed once complete (the writers of
:mod:`bidastereo.io` do this), so an interrupted run leaves only complete files under these
names. Existing files are refused, replaced (``overwrite``) or kept (``resume``): a resumed run
writes only the files that are missing, from where the earlier run stopped
(:mod:`bidastereo.jobs`), which is exact because the recorded settings must match (see
``docs/cli.md``).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Literal

import numpy as np

from ..errors import InputError, OutputExistsError
from ..io import (
    PNG16_MAX_DISPARITY,
    AtomicFile,
    DisparityColorizer,
    VideoWriter,
    disparity_to_depth,
    write_npy_disparity,
    write_pfm,
    write_ply,
    write_png16_disparity,
    write_rgb_png,
)
from ..atomic import remove_stale_temporaries
from ..io.pointcloud import write_point_cloud
from ..geometry.rectification import Rectification

logger = logging.getLogger(__name__)

#: Disparity file formats and their file suffixes.
DISPARITY_SUFFIXES: dict[str, str] = {"npy": ".npy", "png16": ".png", "pfm": ".pfm"}

#: Float formats, the only ones depth is written in.
FLOAT_FORMATS: tuple[str, ...] = ("npy", "pfm")

#: Kinds of visualisation.
VISUALISATIONS: tuple[str, ...] = ("png", "mp4")

#: The run's settings file, compared on --resume.
MANIFEST_NAME = "predict.json"

#: What to do with output files that exist: refuse them, replace them, or keep them.
ExistingPolicy = Literal["refuse", "overwrite", "keep"]

#: Where predict writes per-frame files, and the suffixes it writes (--overwrite clears them).
OUTPUT_SUBFOLDERS = ("disparity", "depth", "viz", "pointcloud")
OUTPUT_SUFFIXES = frozenset({".npy", ".png", ".pfm", ".ply"})

_WRITERS: dict[str, Callable[..., Path]] = {
    "npy": write_npy_disparity,
    "png16": write_png16_disparity,
    "pfm": write_pfm,
}


@dataclass(frozen=True)
class OutputOptions:
    """Which files to write for each frame (checked by the command line before any work)."""

    formats: tuple[str, ...] = ("npy",)
    depth: bool = False
    focal: float | None = None
    baseline: float | None = None
    visualisations: tuple[str, ...] = ()
    viz_max: float | None = None
    viz_fps: float = 30.0
    ply_frames: frozenset[int] = frozenset()

    @property
    def depth_formats(self) -> tuple[str, ...]:
        """The requested float formats, or ``npy`` when only ``png16`` was asked for."""
        return tuple(name for name in self.formats if name in FLOAT_FORMATS) or ("npy",)


class PredictionWriter:
    """Writes the outputs of each frame into ``folder`` as the frames arrive.

    ``settings`` are recorded in :data:`MANIFEST_NAME` before the first file. Without
    ``viz_max``, the colour scale is fixed from the first ``scale_frames`` frames, which are
    held back until then. Use it as a context manager: a normal exit writes the held frames
    and finishes the video; an exception discards the unfinished video. ``folder_ready``: the
    folder was prepared already (:meth:`prepare_folder`, by another process), and other writers
    may be writing other frames into it, so this one only writes its files. ``rectification``: the
    calibrated input's (:class:`~bidastereo.rectification.Rectification`); depth and point clouds are
    then on the original left image's pixels and camera frame, from its focal length and baseline.
    """

    def __init__(
        self,
        folder: Path,
        options: OutputOptions,
        settings: Mapping[str, object],
        *,
        existing: ExistingPolicy,
        scale_frames: int,
        folder_ready: bool = False,
        rectification: Rectification | None = None,
    ) -> None:
        self.folder = folder
        self.rectification = rectification
        self.options = options
        self.settings = dict(settings)
        self.existing = existing
        self.scale_frames = scale_frames
        self.colorizer = DisparityColorizer(options.viz_max) if options.visualisations else None
        self.files_written = 0
        self.files_kept = 0
        self._prepared = False
        self._folder_ready = folder_ready
        self._held: list[tuple[int, str, np.ndarray, np.ndarray | None]] = []
        self._video: VideoWriter | None = None

    # ----------------------------------------------------------------------------- paths
    @property
    def manifest_path(self) -> Path:
        return self.folder / MANIFEST_NAME

    @property
    def video_path(self) -> Path:
        return self.folder / "viz.mp4"

    def _per_frame_kinds(self) -> list[tuple[str, str]]:
        """``(subfolder, suffix)`` of every file written for each frame (point clouds aside)."""
        kinds = [("disparity", DISPARITY_SUFFIXES[name]) for name in self.options.formats]
        if self.options.depth:
            kinds += [("depth", DISPARITY_SUFFIXES[name]) for name in self.options.depth_formats]
        if "png" in self.options.visualisations:
            kinds.append(("viz", ".png"))
        return kinds

    def frame_paths(self, index: int, name: str) -> list[Path]:
        """Every file written for frame ``index`` named ``name``."""
        paths = [self.folder / subfolder / f"{name}{suffix}" for subfolder, suffix in self._per_frame_kinds()]
        if index in self.options.ply_frames:
            paths.append(self.folder / "pointcloud" / f"{name}.ply")
        return paths

    def existing_outputs(self, names: Sequence[str] | None) -> list[Path]:
        """Output files present now: those of ``names``, or any ``frame_*`` one when ``None``."""
        found = [path for path in (self.manifest_path, self.video_path) if path.is_file()]
        if names is None:
            kinds = [*self._per_frame_kinds(), ("pointcloud", ".ply")]
            for subfolder, suffix in kinds:
                found += sorted((self.folder / subfolder).glob(f"frame_*{suffix}"))
        else:
            found += [
                path
                for index, name in enumerate(names)
                for path in self.frame_paths(index, name)
                if path.is_file()
            ]
        return found

    def is_complete(self, names: Sequence[str]) -> bool:
        """Whether every file of every frame (and the video, if asked for) exists already."""
        video_done = "mp4" not in self.options.visualisations or self.video_path.is_file()
        return video_done and all(
            path.is_file() for index, name in enumerate(names) for path in self.frame_paths(index, name)
        )

    # ----------------------------------------------------------------------------- checks
    def check(self, names: Sequence[str] | None) -> None:
        """Before any work: apply the policy for existing outputs (``names``: see above)."""
        if self.folder.exists() and not self.folder.is_dir():
            raise InputError(f"out '{self.folder}' is a file, not a folder", cli_hint="--out")
        if self.existing == "overwrite":
            return
        present = self.existing_outputs(names)
        if not present:
            return
        if self.existing == "refuse":
            raise OutputExistsError(
                f"'{self.folder}' holds outputs of an earlier run ({len(present)} files, e.g. "
                f'\'{present[0]}\'); pass existing="resume" to finish that run or existing="overwrite" to '
                "replace them",
                cli_hint="--resume or --overwrite",
            )
        self._check_manifest(present)

    def _check_manifest(self, present: list[Path]) -> None:
        """--resume: the interrupted run must have recorded the same settings."""
        if not self.manifest_path.is_file():
            raise InputError(
                f"cannot resume into '{self.folder}': it holds outputs (e.g. '{present[0]}') but "
                f'no {MANIFEST_NAME}, so their settings are unknown; pass existing="overwrite" instead',
                cli_hint="--overwrite",
            )
        try:
            recorded = json.loads(self.manifest_path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as error:
            raise InputError(f"cannot resume: '{self.manifest_path}' is not valid JSON ({error})") from None
        if not isinstance(recorded, dict):
            raise InputError(f"cannot resume: '{self.manifest_path}' does not hold the settings of a run")
        current = json.loads(json.dumps(self.settings))  # tuples become lists, as recorded
        differences = [
            f"{key}: {recorded.get(key)!r} then, {current.get(key)!r} now"
            for key in sorted(set(recorded) | set(current))
            if recorded.get(key) != current.get(key)
        ]
        if differences:
            raise InputError(
                f"cannot resume into '{self.folder}': the settings differ from the interrupted run's "
                f"({'; '.join(differences)}); repeat its options, or pass "
                'existing="overwrite"',
                cli_hint="--overwrite",
            )
        logger.info("resuming into %s: %d files exist and are kept", self.folder, len(present))

    # ----------------------------------------------------------------------------- writing
    def write(self, index: int, name: str, disparity: np.ndarray, left_image: np.ndarray | None) -> None:
        """Write (or hold back, until the colour scale is fixed) the outputs of one frame.

        ``left_image`` is the input-size RGB left frame; it is needed for point-cloud frames only.
        """
        self._check_png16_range(name, disparity)
        if self.colorizer is not None and self.colorizer.max_disparity is None:
            self._held.append((index, name, disparity, left_image))
            if len(self._held) >= self.scale_frames:
                self._release_held()
            return
        self._write_frame(index, name, disparity, left_image)

    def _check_png16_range(self, name: str, disparity: np.ndarray) -> None:
        """Refuse a frame a 16-bit PNG cannot hold before writing any of its files."""
        if "png16" in self.options.formats and disparity.size and float(disparity.max()) > PNG16_MAX_DISPARITY:
            raise InputError(
                f"frame {name!r} has disparities up to {float(disparity.max()):.2f} px, more than a "
                f'16-bit PNG holds ({PNG16_MAX_DISPARITY} px); use OutputOptions.formats "npy" or "pfm" (float32)',
                cli_hint="--format npy or pfm",
            )

    def _release_held(self) -> None:
        """Fix the colour scale from the held frames, then write them."""
        if not self._held:
            return
        scale = self.colorizer.fix_scale(np.stack([disparity for _, _, disparity, _ in self._held]))
        logger.info("colour scale: 0 to %.3f px", scale)
        held, self._held = self._held, []
        for frame in held:
            self._write_frame(*frame)

    def _write_frame(self, index: int, name: str, disparity: np.ndarray, left_image: np.ndarray | None) -> None:
        self._prepare()
        options = self.options
        for format_name in options.formats:
            path = self.folder / "disparity" / f"{name}{DISPARITY_SUFFIXES[format_name]}"
            self._save(path, _WRITERS[format_name], disparity)
        if options.depth:
            if self.rectification is not None:
                depth = self.rectification.depth_on_left(disparity)
            else:
                depth = disparity_to_depth(disparity, options.focal, options.baseline)
            for format_name in options.depth_formats:
                self._save(
                    self.folder / "depth" / f"{name}{DISPARITY_SUFFIXES[format_name]}",
                    _WRITERS[format_name],
                    depth,
                )
        if self.colorizer is not None:
            image = self.colorizer(disparity)
            if "png" in options.visualisations:
                self._save(self.folder / "viz" / f"{name}.png", write_rgb_png, image)
            if self._video is not None:
                self._video.write(image)
        if index in options.ply_frames:
            path = self.folder / "pointcloud" / f"{name}.ply"
            if self.rectification is not None:
                self._save(path, write_point_cloud, self.rectification.point_cloud(disparity, left_image))
            else:
                self._save(path, write_ply, disparity, left_image, options.focal, options.baseline)

    def _save(self, path: Path, writer: Callable[..., Path], *contents: object) -> None:
        """``writer(path, *contents)``, unless the file exists and the policy keeps existing files."""
        if self.existing == "keep" and path.is_file():
            self.files_kept += 1
            return
        writer(path, *contents, overwrite=self.existing == "overwrite")
        self.files_written += 1

    def _prepare(self) -> None:
        """Prepare the folder (unless it is ready) and open the video, before the first file."""
        if self._prepared:
            return
        self._prepared = True
        self.prepare_folder()
        if "mp4" in self.options.visualisations:
            if self.existing == "keep" and self.video_path.is_file():
                self.files_kept += 1
            else:
                self._video = VideoWriter(
                    self.video_path, self.options.viz_fps, overwrite=self.existing == "overwrite"
                )

    def prepare_folder(self) -> None:
        """Create the folders, apply the policy to earlier outputs and record the settings.

        Runs before the first file; ``predict-many`` runs it once per job, before the job's
        segments write into the folder in parallel.
        """
        if self._folder_ready:
            return
        self._folder_ready = True
        subfolders = {subfolder for subfolder, _ in self._per_frame_kinds()}
        if self.options.ply_frames:
            subfolders.add("pointcloud")
        for subfolder in sorted(subfolders):
            (self.folder / subfolder).mkdir(parents=True, exist_ok=True)
        self.folder.mkdir(parents=True, exist_ok=True)
        if self.existing != "refuse":  # files a killed earlier run was writing
            for folder in [self.folder, *(self.folder / name for name in subfolders)]:
                for path in remove_stale_temporaries(folder):
                    logger.info("removed %s, left by an interrupted run", path)
        if self.existing == "overwrite":
            self._remove_earlier_outputs()
        if not (self.existing == "keep" and self.manifest_path.is_file()):
            with AtomicFile(self.manifest_path, overwrite=self.existing == "overwrite") as output:
                output.temporary_path.write_text(json.dumps(self.settings, indent=2) + "\n", encoding="utf-8")

    def _remove_earlier_outputs(self) -> None:
        """--overwrite: delete every output of an earlier run, of any kind, before the first write.

        Otherwise files that an interrupted overwrite had not reached yet would keep the earlier
        run's values under the new settings, and a later --resume would keep them.
        """
        earlier = [path for path in (self.manifest_path, self.video_path) if path.is_file()]
        for subfolder in OUTPUT_SUBFOLDERS:
            folder = self.folder / subfolder
            if folder.is_dir():
                earlier += [path for path in folder.iterdir() if path.is_file() and path.suffix in OUTPUT_SUFFIXES]
        for path in earlier:
            path.unlink()
        if earlier:
            logger.info("--overwrite: removed %d files of an earlier run from %s", len(earlier), self.folder)

    def __enter__(self) -> PredictionWriter:
        return self

    def __exit__(
        self,
        exception_type: type[BaseException] | None,
        exception: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        if exception_type is None:
            try:
                self._release_held()
            except BaseException:
                self._discard_video()
                raise
            if self._video is not None:
                self._video.close()
                self.files_written += 1
        else:
            self._discard_video()

    def _discard_video(self) -> None:
        if self._video is not None:
            self._video.discard()
