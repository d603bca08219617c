"""The registry of pretrained checkpoints, and the download of the authors' into a local cache.

``bidastereo-compact`` and ``bidastereo-fast``, the models trained by this library, are
*packaged*: their ``.safetensors`` files ship inside the wheel (``bidastereo/pretrained/``, found with
:mod:`importlib.resources`) and is loaded without any network access.

The authors' weights are published as GitHub release assets, not shipped in the wheel, so a
model built from one of their names fetches its ``.pth`` file once and reads it from the cache
afterwards. The download is written to a uniquely named ``.part`` file next to its final name,
checked (sha256 when the registry has one, then the caller's ``validate`` function), and only
then renamed with :func:`os.replace`: an interrupted, truncated or invalid download never leaves
a file under the final name, so a file found in the cache was complete when it was stored.

The authors publish no checksums, so the SHA-256 of a checkpoint is recorded when it first
enters the cache (downloaded, or placed there by hand), in ``<filename>.sha256`` next to it
(``sha256sum`` format), and every later load checks the file against it: a cached file that
changed since is downloaded again, and a download that differs from the recorded digest (the
published file changed) is refused; delete the ``.sha256`` file to accept the new one. A
registry entry's own ``sha256`` takes precedence over the record.

Environment variables:

``BIDASTEREO_CACHE``
    Folder of the downloaded checkpoints and their ``.sha256`` records (default
    ``$XDG_CACHE_HOME/bidastereo``, else ``~/.cache/bidastereo``). A file placed there by hand
    under a registry entry's ``filename`` is used without any network access (and its digest
    recorded at that first use).
``BIDASTEREO_WEIGHTS_URL``
    Base URL of a mirror (or of a local test server): the checkpoint ``filename`` is fetched
    from ``$BIDASTEREO_WEIGHTS_URL/<filename>`` instead of the entry's ``url``. This is the only
    way to override the source, so the CLI and library calls honour it alike.
"""

from __future__ import annotations

import hashlib
import http.client
import importlib.resources
import logging
import os
import tempfile
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from tqdm import tqdm

from .errors import CheckpointError, DownloadError, InputError
from .atomic import write_bytes_atomically

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

logger = logging.getLogger(__name__)

CACHE_ENV = "BIDASTEREO_CACHE"
URL_ENV = "BIDASTEREO_WEIGHTS_URL"

_RELEASE = "https://github.com/TomTomTommi/BiDAStereo/releases/download/v0.0"
_CHUNK = 1 << 20
_USER_AGENT = "bidastereo (python urllib)"


#: The package whose data files are the packaged checkpoints.
PACKAGED_CHECKPOINTS = "bidastereo.pretrained"


@dataclass(frozen=True)
class PretrainedWeights:
    """One registered checkpoint: where it is found and what it was trained on.

    A downloaded entry has a ``url`` and is cached under ``filename``. A packaged entry has
    ``url=None`` and ``packaged``, the name of its file in :data:`PACKAGED_CHECKPOINTS`.
    ``sha256`` is the hex digest to check downloads against. The authors publish none, so the
    built-in entries leave it ``None``; their integrity is then checked against the digest
    recorded at the first download (see the module's docstring), by the ``validate`` function
    given to :func:`download_checkpoint` (the checkpoint schema validator), and a truncated
    transfer is caught by comparing the bytes received with ``Content-Length``.
    ``num_parameters`` counts every value of the stored state dict.
    """

    name: str
    url: str | None
    filename: str
    description: str
    sha256: str | None = None
    num_parameters: int = 12_165_345
    packaged: str | None = None

    def __post_init__(self) -> None:
        if (self.url is None) == (self.packaged is None):
            raise InputError(f"checkpoint entry {self.name!r} needs exactly one of url and packaged")


PRETRAINED: dict[str, PretrainedWeights] = {
    "bidastereo-compact": PretrainedWeights(
        name="bidastereo-compact",
        url=None,
        filename="bidastereo-compact.safetensors",
        packaged="bidastereo-compact.safetensors",
        description=(
            "The compact model trained by this library on synthetic stereo video with DIS optical flow, "
            "photographic textures included (BiDAStereoConfig.compact().with_refinement(): with the "
            "image-guided edge refinement; no RAFT weights; runs with flow='dis'). Shipped in the package."
        ),
        num_parameters=1_759_089,  # BiDAStereoNet(BiDAStereoConfig.compact().with_refinement()): its whole state dict
    ),
    "bidastereo-fast": PretrainedWeights(
        name="bidastereo-fast",
        url=None,
        filename="bidastereo-fast.safetensors",
        packaged="bidastereo-fast.safetensors",
        description=(
            "The fast model trained by this library on synthetic stereo video with DIS optical flow, "
            "photographic textures included (BiDAStereoConfig.fast().with_refinement(): about a tenth of "
            "bidastereo-compact's arithmetic, with the image-guided edge refinement, less accurate; "
            "no RAFT weights; runs with flow='dis'). Shipped in the package."
        ),
        num_parameters=556_129,  # BiDAStereoNet(BiDAStereoConfig.fast().with_refinement()): its whole state dict
    ),
    "bidastereo-sf": PretrainedWeights(
        name="bidastereo-sf",
        url=f"{_RELEASE}/bidastereo_sf.pth",
        filename="bidastereo_sf.pth",
        description="Trained on SceneFlow (FlyingThings3D, Driving, Monkaa).",
    ),
    "bidastereo-sf-dr": PretrainedWeights(
        name="bidastereo-sf-dr",
        url=f"{_RELEASE}/bidastereo_sf_dr.pth",
        filename="bidastereo_sf_dr.pth",
        description="Trained on SceneFlow and Dynamic Replica.",
    ),
}


def list_pretrained() -> list[str]:
    """Return the registered checkpoint names, sorted."""
    return sorted(PRETRAINED)


def cache_dir() -> Path:
    """Return the checkpoint cache folder (``$BIDASTEREO_CACHE``, else the XDG cache)."""
    explicit = os.environ.get(CACHE_ENV)
    if explicit:
        return Path(explicit).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg and Path(xdg).is_absolute():  # the XDG spec says to ignore relative paths
        return Path(xdg) / "bidastereo"
    return Path.home() / ".cache" / "bidastereo"


def _entry(name: str) -> PretrainedWeights:
    try:
        return PRETRAINED[name]
    except KeyError:
        raise CheckpointError(
            f"unknown pretrained checkpoint {name!r}; registered names: "
            f"{', '.join(list_pretrained())}"
        ) from None


def packaged_root() -> Traversable:
    """The folder of the packaged checkpoints (inside the installed package, also from a wheel)."""
    return importlib.resources.files(PACKAGED_CHECKPOINTS)


def packaged_checkpoint(
    name: str,
    *,
    validate: Callable[[Path], None] | None = None,
    cache: str | os.PathLike[str] | None = None,
) -> Path:
    """Return the local path of the packaged checkpoint ``name``, with no network access.

    ``validate(path)`` is called on it; a ``CheckpointError`` from it is raised again saying
    that the packaged file is invalid. Raises ``CheckpointError`` when ``name`` is not a
    packaged entry or its file is absent from this installation. A package that is not a
    folder on disk (a zip) has the file copied once into ``cache`` (default :func:`cache_dir`).
    """
    entry = _entry(name)
    if entry.packaged is None:
        raise CheckpointError(f"checkpoint {name!r} is not packaged with bidastereo; it is downloaded from {entry.url}")
    resource = packaged_root().joinpath(entry.packaged)
    if not resource.is_file():
        raise CheckpointError(
            f"the packaged checkpoint {name!r} is missing: this installation of bidastereo has no file "
            f"{resource} (a development checkout before the model was trained, or an incomplete "
            f"install); install a released bidastereo, or pass the path of a trained .safetensors "
            f"file instead of the name"
        )
    if isinstance(resource, Path):
        path = resource
    else:  # not a folder on disk: copy it out once, so that a path outlives this call
        folder = Path(cache).expanduser() if cache is not None else cache_dir()
        path = folder / entry.filename
        data = resource.read_bytes()
        if not path.is_file() or path.read_bytes() != data:
            folder.mkdir(parents=True, exist_ok=True)
            write_bytes_atomically(path, data, overwrite=True)
    if validate is not None:
        try:
            validate(path)
        except CheckpointError as err:
            raise CheckpointError(f"the packaged checkpoint {name!r} ({path}) is not valid: {err}") from err
    return path


def _source_url(entry: PretrainedWeights) -> str:
    base = os.environ.get(URL_ENV)
    return f"{base.rstrip('/')}/{entry.filename}" if base else entry.url


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _record_path(checkpoint: Path) -> Path:
    """Where the SHA-256 of a cached ``checkpoint`` is recorded: ``<name>.sha256`` next to it."""
    return checkpoint.with_name(checkpoint.name + ".sha256")


def _recorded_sha256(checkpoint: Path) -> str | None:
    """The digest recorded for ``checkpoint`` (``None``: no record, or not a ``sha256sum`` line)."""
    try:
        fields = _record_path(checkpoint).read_text().split()
    except (OSError, UnicodeDecodeError):
        return None
    digest = fields[0].lower() if fields else ""
    if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
        logger.warning("ignoring the malformed sha256 record %s", _record_path(checkpoint))
        return None
    return digest


def _record_sha256(checkpoint: Path, digest: str) -> None:
    write_bytes_atomically(_record_path(checkpoint), f"{digest}  {checkpoint.name}\n".encode(), overwrite=True)


def _check(
    path: Path, entry: PretrainedWeights, validate: Callable[[Path], None] | None, target: Path, recorded: str | None
) -> str:
    """Return the sha256 of ``path`` (``target`` or its download); raise ``DownloadError`` when it
    differs from the registry's digest or, without one, from ``recorded`` (``target``'s record);
    ``validate``'s own errors propagate."""
    actual = _sha256(path)
    expected = entry.sha256.lower() if entry.sha256 is not None else recorded
    if expected is not None and actual != expected:
        source = "" if entry.sha256 is not None else f" (recorded when it entered the cache, in {_record_path(target)})"
        raise DownloadError(f"checkpoint {entry.name!r} has sha256 {actual}, expected {expected}{source}")
    if validate is not None:
        validate(path)
    return actual


def _fetch(url: str, dest: Path, *, label: str, progress: bool, timeout: float) -> None:
    """Stream ``url`` into ``dest``; raise on HTTP errors and short bodies."""
    request = urllib.request.Request(url, headers={"User-Agent": _USER_AGENT})
    with urllib.request.urlopen(request, timeout=timeout) as response, dest.open("wb") as out:
        length = response.headers.get("Content-Length")
        expected = int(length) if length is not None and length.isdigit() else None
        received = 0
        with tqdm(
            total=expected,
            unit="B",
            unit_scale=True,
            unit_divisor=1024,
            desc=label,
            disable=not progress,
        ) as bar:
            while chunk := response.read(_CHUNK):
                out.write(chunk)
                received += len(chunk)
                bar.update(len(chunk))
    if expected is not None and received != expected:
        raise http.client.IncompleteRead(b"", expected - received)


def download_checkpoint(
    name: str,
    *,
    cache: str | os.PathLike[str] | None = None,
    validate: Callable[[Path], None] | None = None,
    progress: bool = False,
    timeout: float = 60.0,
) -> Path:
    """Return the local path of the registered checkpoint ``name``, downloading it if needed.

    A file already in ``cache`` (default :func:`cache_dir`) that passes the checks is returned
    without network access; one that fails them is downloaded again. The checks are the
    registry's sha256 or, without one, the sha256 recorded when the file entered the cache
    (``<filename>.sha256`` next to it; recorded now if there is none yet), then ``validate(path)``, which is
    also called on the downloaded file before it gets its final name; a ``CheckpointError`` from it
    is raised again naming the URL and the manual path, any other exception propagates
    unchanged. ``timeout`` is in seconds per socket operation.

    Raises ``CheckpointError`` for an unknown name, and ``DownloadError`` when the file cannot
    be fetched or fails its sha256 (a download that differs from the recorded digest included:
    delete the record to accept a changed file); the message names the URL and the path at
    which the file can be placed by hand. No file is left under the final name, nor a temporary one, on error.
    A packaged entry is not downloaded: it is :func:`packaged_checkpoint`'s file.
    """
    entry = _entry(name)
    if entry.packaged is not None:
        return packaged_checkpoint(name, validate=validate, cache=cache)
    folder = Path(cache).expanduser() if cache is not None else cache_dir()
    target = folder / entry.filename
    url = _source_url(entry)

    recorded = _recorded_sha256(target)
    if target.is_file():
        try:
            digest = _check(target, entry, validate, target, recorded)
        except (CheckpointError, DownloadError) as err:
            logger.warning("cached checkpoint %s is invalid (%s); downloading again", target, err)
        else:
            if recorded is None:  # placed by hand, or downloaded before digests were recorded
                _record_sha256(target, digest)
            logger.debug("using cached checkpoint %s", target)
            return target

    manual = (
        f"download {url} by hand and save it as {target} (set {CACHE_ENV} to use another "
        f"cache folder, or {URL_ENV} to download from a mirror)"
    )
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, temp_name = tempfile.mkstemp(prefix=f"{entry.filename}.", suffix=".part", dir=folder)
    except OSError as err:
        raise DownloadError(f"cannot write to the cache folder {folder}: {err}; {manual}") from err
    os.close(fd)
    temp = Path(temp_name)
    try:
        logger.info("downloading checkpoint %r from %s to %s", name, url, target)
        try:
            _fetch(url, temp, label=entry.filename, progress=progress, timeout=timeout)
        except (OSError, http.client.HTTPException, ValueError) as err:  # ValueError: a malformed URL
            if isinstance(err, urllib.error.HTTPError):
                err.close()  # it holds the open response
            raise DownloadError(
                f"could not download checkpoint {name!r} from {url}: {err}; {manual}"
            ) from err
        try:
            digest = _check(temp, entry, validate, target, recorded)
        except DownloadError as err:
            accept = (
                f"; if the published file changed, delete {_record_path(target)} to accept it"
                if entry.sha256 is None else ""
            )
            raise DownloadError(f"{err}; downloaded from {url}{accept}; {manual}") from err
        except CheckpointError as err:
            raise CheckpointError(
                f"the file downloaded from {url} for {name!r} is not a valid checkpoint: {err}; {manual}"
            ) from err
        os.replace(temp, target)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    if recorded is None:
        _record_sha256(target, digest)
    return target


def resolve_checkpoint(
    name_or_path: str | os.PathLike[str],
    *,
    cache: str | os.PathLike[str] | None = None,
    validate: Callable[[Path], None] | None = None,
    progress: bool = False,
    timeout: float = 60.0,
) -> Path:
    """Return ``name_or_path`` if it is an existing file, else the file of a registered name.

    A packaged name gives its file in the package (validated, no network); any other registered
    name is downloaded. The keyword arguments are those of :func:`download_checkpoint`; an
    existing file is returned as is, not validated. Anything else raises ``CheckpointError``.
    """
    path = Path(name_or_path).expanduser()
    if path.is_file():
        return path
    name = os.fspath(name_or_path)
    if name in PRETRAINED:
        return download_checkpoint(
            name, cache=cache, validate=validate, progress=progress, timeout=timeout
        )
    raise CheckpointError(
        f"{name!r} is neither an existing file nor a registered checkpoint name; "
        f"registered names: {', '.join(list_pretrained())}"
    )
