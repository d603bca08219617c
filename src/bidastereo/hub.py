"""The registry of the authors' pretrained checkpoints, and their download into a local cache.

BiDAStereo's weights are published as GitHub release assets, not shipped in the wheel, so a
model built from a registered name fetches its ``.pth`` file once and reads it from the cache
afterwards. The download is written to a uniquely named ``.part`` file next to its final name,
checked (sha256 when the registry has one, then the caller's ``validate`` function), and only
then renamed with :func:`os.replace`: an interrupted, truncated or invalid download never leaves
a file under the final name, so a file found in the cache was complete when it was stored.

Environment variables:

``BIDASTEREO_CACHE``
    Folder of the downloaded checkpoints (default ``$XDG_CACHE_HOME/bidastereo``, else
    ``~/.cache/bidastereo``). A file placed there by hand under a registry entry's
    ``filename`` is used without any network access.
``BIDASTEREO_WEIGHTS_URL``
    Base URL of a mirror (or of a local test server): the checkpoint ``filename`` is fetched
    from ``$BIDASTEREO_WEIGHTS_URL/<filename>`` instead of the entry's ``url``. This is the only
    way to override the source, so the CLI and library calls honour it alike.
"""

from __future__ import annotations

import hashlib
import http.client
import logging
import os
import tempfile
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from .errors import CheckpointError, DownloadError

logger = logging.getLogger(__name__)

CACHE_ENV = "BIDASTEREO_CACHE"
URL_ENV = "BIDASTEREO_WEIGHTS_URL"

_RELEASE = "https://github.com/TomTomTommi/BiDAStereo/releases/download/v0.0"
_CHUNK = 1 << 20
_USER_AGENT = "bidastereo (python urllib)"


@dataclass(frozen=True)
class PretrainedWeights:
    """One released checkpoint: where it is published and what it was trained on.

    ``sha256`` is the hex digest to check downloads against. The authors publish none, so the
    built-in entries leave it ``None``; their integrity is then checked by the ``validate``
    function given to :func:`download_checkpoint` (the checkpoint schema validator), and a
    truncated transfer is caught by comparing the bytes received with ``Content-Length``.
    """

    name: str
    url: str
    filename: str
    description: str
    sha256: str | None = None
    num_parameters: int = 12_165_345


PRETRAINED: dict[str, PretrainedWeights] = {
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


def _source_url(entry: PretrainedWeights) -> str:
    base = os.environ.get(URL_ENV)
    return f"{base.rstrip('/')}/{entry.filename}" if base else entry.url


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _check(path: Path, entry: PretrainedWeights, validate: Callable[[Path], None] | None) -> None:
    """Raise ``DownloadError`` on a sha256 mismatch; ``validate``'s own errors propagate."""
    if entry.sha256 is not None:
        actual = _sha256(path)
        if actual != entry.sha256.lower():
            raise DownloadError(
                f"checkpoint {entry.name!r} has sha256 {actual}, expected {entry.sha256}"
            )
    if validate is not None:
        validate(path)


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
    without network access; one that fails them is downloaded again. ``validate(path)`` is
    called on the downloaded file before it gets its final name; a ``CheckpointError`` from it
    is raised again naming the URL and the manual path, any other exception propagates
    unchanged. ``timeout`` is in seconds per socket operation.

    Raises ``CheckpointError`` for an unknown name, and ``DownloadError`` when the file cannot
    be fetched or fails its sha256; the message names the URL and the path at which the file
    can be placed by hand. No file is left under the final name, nor a temporary one, on error.
    """
    entry = _entry(name)
    folder = Path(cache).expanduser() if cache is not None else cache_dir()
    target = folder / entry.filename
    url = _source_url(entry)

    if target.is_file():
        try:
            _check(target, entry, validate)
        except (CheckpointError, DownloadError) as err:
            logger.warning("cached checkpoint %s is invalid (%s); downloading again", target, err)
        else:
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
            _check(temp, entry, validate)
        except DownloadError as err:
            raise DownloadError(f"{err}; downloaded from {url}; {manual}") from err
        except CheckpointError as err:
            raise CheckpointError(
                f"the file downloaded from {url} for {name!r} is not a valid checkpoint: {err}; {manual}"
            ) from err
        os.replace(temp, target)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    return target


def resolve_checkpoint(
    name_or_path: str | os.PathLike[str],
    *,
    cache: str | os.PathLike[str] | None = None,
    validate: Callable[[Path], None] | None = None,
    progress: bool = False,
    timeout: float = 60.0,
) -> Path:
    """Return ``name_or_path`` if it is an existing file, else download it as a registered name.

    The keyword arguments are those of :func:`download_checkpoint`; an existing file is
    returned as is, not validated. Anything else raises ``CheckpointError``.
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
