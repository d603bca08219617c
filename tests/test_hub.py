"""Tests of the pretrained-checkpoint registry and download, against a local HTTP server.

The server runs in a thread on 127.0.0.1 and serves files from a temporary folder; it can be
told to answer 404, to send a short body, to drop the connection mid-file, or to stall. It
counts the requests it gets, so a cache hit can be shown to make none. Nothing leaves the host.
"""

from __future__ import annotations

import hashlib
import http.server
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlparse

import pytest

from bidastereo.errors import CheckpointError, DownloadError
from bidastereo.hub import (
    CACHE_ENV,
    PRETRAINED,
    URL_ENV,
    PretrainedWeights,
    cache_dir,
    download_checkpoint,
    list_pretrained,
    resolve_checkpoint,
)

NAME = "bidastereo-sf-dr"
FILENAME = PRETRAINED[NAME].filename
PAYLOAD = bytes(range(256)) * 6000 + b"tail"  # about 1.5 MB: more than one read chunk
TIMEOUT = 2.0  # seconds; every local request finishes far sooner
RELEASE = "https://github.com/TomTomTommi/BiDAStereo/releases/download/v0.0/"


@dataclass
class ServerState:
    """What the handler serves and how it misbehaves; read by the handler threads."""

    root: Path
    mode: str = "ok"  # "ok", "404", "truncate", "drop" or "slow"
    requests: list[str] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)


@dataclass
class Server:
    """A running test server: its base URL and its shared state."""

    url: str
    state: ServerState


def _handler(state: ServerState) -> type[http.server.BaseHTTPRequestHandler]:
    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            state.requests.append(self.path)
            path = state.root / self.path.lstrip("/")
            if state.mode == "404" or not path.is_file():
                self.send_error(404)
                return
            if state.mode == "slow" and state.stop.wait(10.0):
                return  # the test is over; the client has given up long ago
            body = path.read_bytes()
            length = len(body) + 1000 if state.mode == "truncate" else len(body)
            self.send_response(200)
            self.send_header("Content-Type", "application/octet-stream")
            self.send_header("Content-Length", str(length))
            self.end_headers()
            if state.mode in ("truncate", "drop"):
                self.wfile.write(body[: len(body) // 2])
                self.wfile.flush()
                self.connection.shutdown(socket.SHUT_RDWR)
                return
            self.wfile.write(body)

        def log_message(self, format: str, *args: object) -> None:
            """Keep the test output quiet."""

    return Handler


@pytest.fixture
def server(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Server]:
    """Serve ``tmp_path/served`` on 127.0.0.1 and point the cache and the weights URL at it."""
    root = tmp_path / "served"
    root.mkdir()
    (root / FILENAME).write_bytes(PAYLOAD)
    state = ServerState(root)
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _handler(state))
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05})
    thread.start()
    url = f"http://127.0.0.1:{httpd.server_address[1]}"
    for var in ("http_proxy", "HTTP_PROXY", "https_proxy", "HTTPS_PROXY", "all_proxy", "ALL_PROXY"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv(URL_ENV, url)
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    try:
        yield Server(url, state)
    finally:
        state.stop.set()
        httpd.shutdown()
        httpd.server_close()
        thread.join(timeout=5.0)


def _assert_nothing_left(folder: Path) -> None:
    """No file under the final name and no temporary ``.part`` file in ``folder``."""
    assert not (folder / FILENAME).exists()
    assert not list(folder.glob("*.part"))


def test_registry_metadata() -> None:
    assert list_pretrained() == ["bidastereo-compact", "bidastereo-fast", "bidastereo-sf", "bidastereo-sf-dr"]
    for key, entry in PRETRAINED.items():
        assert entry.name == key
        if entry.packaged is not None:  # tested in test_trained_checkpoint.py and test_packaged_models.py
            continue
        assert urlparse(entry.url).scheme == "https"
        assert entry.url.startswith(RELEASE)
        assert entry.url.rsplit("/", 1)[1] == entry.filename
        assert entry.filename.endswith(".pth")
        assert entry.description
        assert entry.sha256 is None  # the authors publish none: the first download's digest is recorded instead
        assert entry.num_parameters == 12_165_345
    assert "SceneFlow" in PRETRAINED["bidastereo-sf"].description
    assert "Dynamic Replica" in PRETRAINED["bidastereo-sf-dr"].description


def test_registry_entries_are_frozen() -> None:
    with pytest.raises(AttributeError):
        PRETRAINED[NAME].url = "http://example.invalid/x.pth"  # type: ignore[misc]


def test_cache_dir_precedence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "explicit"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "explicit"
    monkeypatch.delenv(CACHE_ENV)
    assert cache_dir() == tmp_path / "xdg" / "bidastereo"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "bidastereo"


def test_download_lands_in_cache_and_second_call_makes_no_request(
    server: Server, tmp_path: Path
) -> None:
    path = download_checkpoint(NAME, progress=True, timeout=TIMEOUT)
    assert path == tmp_path / "cache" / FILENAME
    assert path.read_bytes() == PAYLOAD
    assert server.state.requests == [f"/{FILENAME}"]
    assert not list(path.parent.glob("*.part"))

    assert download_checkpoint(NAME, timeout=TIMEOUT) == path
    assert len(server.state.requests) == 1


def _record(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


DIGEST = hashlib.sha256(PAYLOAD).hexdigest()


def test_first_download_records_its_sha256_in_sha256sum_format(server: Server, tmp_path: Path) -> None:
    path = download_checkpoint(NAME, timeout=TIMEOUT)
    assert _record(path).read_text() == f"{DIGEST}  {FILENAME}\n"
    assert sorted(p.name for p in path.parent.iterdir()) == [FILENAME, FILENAME + ".sha256"]


def test_a_cached_file_that_changed_since_its_download_is_downloaded_again(server: Server, tmp_path: Path) -> None:
    path = download_checkpoint(NAME, timeout=TIMEOUT)
    damaged = bytearray(PAYLOAD)
    damaged[1000] ^= 1  # one bit: same size, and a validator that reads only the keys would not notice
    path.write_bytes(bytes(damaged))
    seen: list[Path] = []
    assert download_checkpoint(NAME, validate=seen.append, timeout=TIMEOUT) == path
    assert path.read_bytes() == PAYLOAD and len(server.state.requests) == 2
    assert len(seen) == 1  # the damaged file failed on its digest, before validate; the download passed
    assert _record(path).read_text() == f"{DIGEST}  {FILENAME}\n"


def test_a_download_that_differs_from_the_recorded_sha256_is_refused(server: Server, tmp_path: Path) -> None:
    path = download_checkpoint(NAME, timeout=TIMEOUT)
    path.unlink()  # gone from the cache; meanwhile the published file changed
    (server.state.root / FILENAME).write_bytes(b"another file " + PAYLOAD)
    with pytest.raises(DownloadError) as info:
        download_checkpoint(NAME, timeout=TIMEOUT)
    message = str(info.value)
    actual = hashlib.sha256(b"another file " + PAYLOAD).hexdigest()
    assert f"has sha256 {actual}, expected {DIGEST} (recorded when it entered the cache, in {_record(path)})" in message
    assert f"delete {_record(path)} to accept it" in message
    _assert_nothing_left(path.parent)
    _record(path).unlink()  # accepting the new file, as the message says
    assert download_checkpoint(NAME, timeout=TIMEOUT).read_bytes() == b"another file " + PAYLOAD


def test_a_file_placed_by_hand_is_recorded_at_first_use_and_checked_after(server: Server, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / FILENAME).write_bytes(PAYLOAD)
    path = download_checkpoint(NAME, timeout=TIMEOUT)
    assert _record(path).read_text() == f"{DIGEST}  {FILENAME}\n" and server.state.requests == []
    path.write_bytes(PAYLOAD[:-1])
    assert download_checkpoint(NAME, timeout=TIMEOUT).read_bytes() == PAYLOAD  # it changed: fetched again
    assert len(server.state.requests) == 1


def test_explicit_cache_argument_wins(server: Server, tmp_path: Path) -> None:
    path = download_checkpoint(NAME, cache=tmp_path / "other", timeout=TIMEOUT)
    assert path == tmp_path / "other" / FILENAME
    assert not (tmp_path / "cache").exists()


def test_file_placed_by_hand_is_used_without_network(server: Server, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / FILENAME).write_bytes(b"placed by hand")
    seen: list[Path] = []
    path = download_checkpoint(NAME, validate=seen.append, timeout=TIMEOUT)
    assert path.read_bytes() == b"placed by hand"
    assert seen == [path]
    assert server.state.requests == []


def test_invalid_cached_file_is_downloaded_again(server: Server, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / FILENAME).write_bytes(b"junk")

    def validate(path: Path) -> None:
        if path.read_bytes() != PAYLOAD:
            raise CheckpointError("bad keys")

    path = download_checkpoint(NAME, validate=validate, timeout=TIMEOUT)
    assert path.read_bytes() == PAYLOAD
    assert len(server.state.requests) == 1


def _register_with_sha(monkeypatch: pytest.MonkeyPatch, sha256: str) -> str:
    name = "test-with-sha"
    entry = PretrainedWeights(name, RELEASE + FILENAME, FILENAME, "test entry", sha256=sha256)
    monkeypatch.setitem(PRETRAINED, name, entry)
    return name


def test_sha256_match_is_accepted(server: Server, monkeypatch: pytest.MonkeyPatch) -> None:
    name = _register_with_sha(monkeypatch, hashlib.sha256(PAYLOAD).hexdigest().upper())
    assert download_checkpoint(name, timeout=TIMEOUT).read_bytes() == PAYLOAD


def test_sha256_mismatch_leaves_nothing(
    server: Server, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    name = _register_with_sha(monkeypatch, "0" * 64)
    with pytest.raises(DownloadError, match="sha256") as info:
        download_checkpoint(name, timeout=TIMEOUT)
    assert str(tmp_path / "cache" / FILENAME) in str(info.value)
    _assert_nothing_left(tmp_path / "cache")


def test_validate_error_propagates_and_leaves_nothing(server: Server, tmp_path: Path) -> None:
    seen: list[Path] = []

    def validate(path: Path) -> None:
        seen.append(path)
        assert path.read_bytes() == PAYLOAD  # validated before the rename, fully written
        raise CheckpointError("missing key 'fnet.conv1.weight'")

    with pytest.raises(CheckpointError, match="fnet.conv1.weight"):
        download_checkpoint(NAME, validate=validate, timeout=TIMEOUT)
    assert len(seen) == 1
    assert seen[0].parent == tmp_path / "cache"
    assert seen[0].name.endswith(".part")
    _assert_nothing_left(tmp_path / "cache")


def test_http_404_names_url_and_manual_path(server: Server, tmp_path: Path) -> None:
    server.state.mode = "404"
    with pytest.raises(DownloadError) as info:
        download_checkpoint(NAME, timeout=TIMEOUT)
    message = str(info.value)
    assert f"{server.url}/{FILENAME}" in message
    assert str(tmp_path / "cache" / FILENAME) in message
    assert CACHE_ENV in message
    assert "404" in message
    assert len(server.state.requests) == 1
    _assert_nothing_left(tmp_path / "cache")


def test_connection_refused_names_url_and_manual_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))  # bound, never listening: connections are refused
        url = f"http://127.0.0.1:{sock.getsockname()[1]}"
        monkeypatch.setenv(URL_ENV, url)
        with pytest.raises(DownloadError) as info:
            download_checkpoint(NAME, cache=tmp_path / "cache", timeout=TIMEOUT)
    message = str(info.value)
    assert f"{url}/{FILENAME}" in message
    assert str(tmp_path / "cache" / FILENAME) in message
    assert CACHE_ENV in message
    _assert_nothing_left(tmp_path / "cache")


@pytest.mark.parametrize("mode", ["truncate", "drop"])
def test_incomplete_body_leaves_nothing(server: Server, tmp_path: Path, mode: str) -> None:
    server.state.mode = mode
    with pytest.raises(DownloadError) as info:
        download_checkpoint(NAME, timeout=TIMEOUT)
    assert f"{server.url}/{FILENAME}" in str(info.value)
    _assert_nothing_left(tmp_path / "cache")


def test_timeout_leaves_nothing(server: Server, tmp_path: Path) -> None:
    server.state.mode = "slow"
    with pytest.raises(DownloadError) as info:
        download_checkpoint(NAME, timeout=0.2)
    assert f"{server.url}/{FILENAME}" in str(info.value)
    _assert_nothing_left(tmp_path / "cache")


def test_unknown_name_lists_registered_names(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError) as info:
        download_checkpoint("bidastereo-kitti", cache=tmp_path)
    for name in PRETRAINED:
        assert name in str(info.value)
    assert not any(tmp_path.iterdir())


def test_resolve_existing_path_is_returned_as_is(server: Server, tmp_path: Path) -> None:
    local = tmp_path / "mine.pth"
    local.write_bytes(b"weights")
    assert resolve_checkpoint(local) == local
    assert resolve_checkpoint(str(local)) == local
    assert server.state.requests == []


def test_resolve_registered_name_downloads(server: Server, tmp_path: Path) -> None:
    path = resolve_checkpoint(NAME, timeout=TIMEOUT)
    assert path == tmp_path / "cache" / FILENAME
    assert path.read_bytes() == PAYLOAD


def test_resolve_anything_else_is_an_error(tmp_path: Path) -> None:
    for bad in (tmp_path / "missing.pth", tmp_path, "bidastereo-kitti"):
        with pytest.raises(CheckpointError, match="neither an existing file") as info:
            resolve_checkpoint(bad, cache=tmp_path / "cache")
        for name in PRETRAINED:
            assert name in str(info.value)


def test_a_mirror_url_without_scheme_is_a_download_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(URL_ENV, "mirror")
    with pytest.raises(DownloadError, match=f"from mirror/{FILENAME}") as info:
        download_checkpoint(NAME, cache=tmp_path / "cache", timeout=TIMEOUT)
    assert str(tmp_path / "cache" / FILENAME) in str(info.value)
    _assert_nothing_left(tmp_path / "cache")
