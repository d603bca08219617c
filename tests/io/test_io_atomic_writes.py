"""Every writer is atomic and refuses to overwrite unless asked; failures leave nothing behind."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from bidastereo.errors import InputError, OutputExistsError
from bidastereo.io import (
    AtomicFile,
    colorize_disparity,
    write_npy_disparity,
    write_pfm,
    write_ply,
    write_png16_disparity,
    write_rgb_png,
)
from bidastereo.io import images as images_module

DISPARITY = np.full((4, 6), 3.5, dtype=np.float32)
IMAGE = np.full((4, 6, 3), 90, dtype=np.uint8)
COLOURED = colorize_disparity(DISPARITY, max_disparity=8.0)

#: (file name, writer called as writer(path, overwrite=...)) for every file writer.
WRITERS: list[tuple[str, Callable[..., Path]]] = [
    ("disparity.png", lambda path, **options: write_png16_disparity(path, DISPARITY, **options)),
    ("disparity.npy", lambda path, **options: write_npy_disparity(path, DISPARITY, **options)),
    ("disparity.pfm", lambda path, **options: write_pfm(path, DISPARITY, **options)),
    ("colour.png", lambda path, **options: write_rgb_png(path, COLOURED, **options)),
    ("cloud.ply", lambda path, **options: write_ply(path, DISPARITY, IMAGE, 100.0, 0.1, **options)),
]
WRITER_IDS = [name for name, _ in WRITERS]


@pytest.mark.parametrize(("name", "writer"), WRITERS, ids=WRITER_IDS)
def test_writer_leaves_only_its_file(
    tmp_path: Path, name: str, writer: Callable[..., Path]
) -> None:
    assert writer(tmp_path / name) == tmp_path / name
    assert [path.name for path in tmp_path.iterdir()] == [name]


@pytest.mark.parametrize(("name", "writer"), WRITERS, ids=WRITER_IDS)
def test_writer_refuses_to_overwrite(
    tmp_path: Path, name: str, writer: Callable[..., Path]
) -> None:
    path = tmp_path / name
    path.write_bytes(b"original")
    with pytest.raises(OutputExistsError, match=f"'.*{name}' exists already; pass overwrite=True"):
        writer(path)
    assert path.read_bytes() == b"original"
    assert [entry.name for entry in tmp_path.iterdir()] == [name]
    writer(path, overwrite=True)
    assert path.read_bytes() != b"original"
    assert [entry.name for entry in tmp_path.iterdir()] == [name]


def test_failing_encoder_leaves_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken_encoder(*arguments: object) -> None:
        raise RuntimeError("encoder crashed")

    monkeypatch.setattr(images_module.cv2, "imencode", broken_encoder)
    with pytest.raises(RuntimeError, match="encoder crashed"):
        write_png16_disparity(tmp_path / "disparity.png", DISPARITY)
    with pytest.raises(RuntimeError, match="encoder crashed"):
        write_rgb_png(tmp_path / "colour.png", IMAGE)
    assert list(tmp_path.iterdir()) == []


def test_failure_midway_keeps_the_original(tmp_path: Path) -> None:
    path = tmp_path / "result.bin"
    path.write_bytes(b"original")
    with pytest.raises(RuntimeError, match="disk full"):
        with AtomicFile(path, overwrite=True) as output:
            output.temporary_path.write_bytes(b"half of the new con")
            assert output.temporary_path.parent == tmp_path
            raise RuntimeError("disk full")
    assert path.read_bytes() == b"original"
    assert [entry.name for entry in tmp_path.iterdir()] == ["result.bin"]


def test_atomic_file_keeps_extension_and_refuses_bad_destinations(tmp_path: Path) -> None:
    output = AtomicFile(tmp_path / "frame.png")
    output.open()
    assert output.temporary_path.suffix == ".png" and output.temporary_path.name.startswith(".")
    output.discard()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="does not exist"):
        AtomicFile(tmp_path / "missing" / "frame.png")
    with pytest.raises(InputError, match="it is a folder"):
        AtomicFile(tmp_path, overwrite=True)


def test_file_created_meanwhile_is_not_overwritten(tmp_path: Path) -> None:
    path = tmp_path / "result.bin"
    with pytest.raises(OutputExistsError, match="appeared while it was being written"):
        with AtomicFile(path) as output:
            output.temporary_path.write_bytes(b"new")
            path.write_bytes(b"someone else's")
    assert path.read_bytes() == b"someone else's"
    assert [entry.name for entry in tmp_path.iterdir()] == ["result.bin"]


def test_remove_stale_temporaries_deletes_only_atomic_file_leftovers(tmp_path):
    from bidastereo.io import AtomicFile, remove_stale_temporaries

    leftover = AtomicFile(tmp_path / "frame.npy").open()  # as if the process had been killed
    keep = [tmp_path / ".hidden", tmp_path / ".frame.notatmp.tmp.npy", tmp_path / "frame.npy.tmp"]
    for path in keep:
        path.write_bytes(b"x")
    assert remove_stale_temporaries(tmp_path) == [leftover]
    assert not leftover.exists() and all(path.exists() for path in keep)


def test_remove_stale_temporaries_of_chosen_stems_only(tmp_path: Path) -> None:
    """A writer sharing a folder with others removes only the leftovers of its own files."""
    from bidastereo.io import remove_stale_temporaries

    mine = [AtomicFile(tmp_path / name).open() for name in ("frame_000003.npy", "frame.7.pfm")]
    others = AtomicFile(tmp_path / "frame_000004.npy").open()
    assert sorted(remove_stale_temporaries(tmp_path, stems={"frame_000003", "frame.7"})) == sorted(mine)
    assert others.exists() and not any(path.exists() for path in mine)


def test_no_temporary_file_exists_before_the_with_block(tmp_path: Path) -> None:
    """Created in the constructor, it would leak if Ctrl-C came before ``with`` took over."""
    output = AtomicFile(tmp_path / "frame.npy")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="no temporary file yet"):
        output.temporary_path
    with output:
        assert [path.name for path in tmp_path.iterdir()] == [output.temporary_path.name]
        output.temporary_path.write_bytes(b"data")
    assert [path.name for path in tmp_path.iterdir()] == ["frame.npy"]


def test_interrupt_right_after_creating_the_temporary_file_removes_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from bidastereo import atomic

    def interrupted_close(descriptor: int) -> None:  # the file exists now; Ctrl-C arrives
        real_close(descriptor)
        raise KeyboardInterrupt

    real_close = atomic.os.close
    monkeypatch.setattr(atomic.os, "close", interrupted_close)
    with pytest.raises(KeyboardInterrupt):
        with AtomicFile(tmp_path / "frame.pfm"):
            pytest.fail("the block must not run")
    assert list(tmp_path.iterdir()) == []
    assert not [path for path in atomic._UNFINISHED if path.parent == tmp_path]  # nothing left to delete at exit


def run_python(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120)


def test_interrupt_that_no_try_sees_leaves_no_temporary_once_the_process_exits(tmp_path: Path) -> None:
    # Ctrl-C landing as __exit__ is called (or in a type checker's wrapper around it): the
    # exception leaves AtomicFile's code before any of its `try` blocks begins.
    result = run_python(
        f"""
        from bidastereo.io import AtomicFile

        def interrupted_exit(self, *exception):
            raise KeyboardInterrupt

        AtomicFile.__exit__ = interrupted_exit
        with AtomicFile({str(tmp_path / "frame.pfm")!r}) as output:
            output.temporary_path.write_bytes(b"complete but never committed")
        """
    )
    assert "KeyboardInterrupt" in result.stderr, result.stderr
    assert list(tmp_path.iterdir()) == []


def test_an_unfinished_temporary_of_a_relative_path_is_deleted_after_a_change_of_folder(tmp_path: Path) -> None:
    result = run_python(
        f"""
        import os
        from bidastereo.io import AtomicFile

        os.chdir({str(tmp_path)!r})
        AtomicFile("frame.pfm").open()  # never committed nor discarded
        os.chdir("/")
        """
    )
    assert result.returncode == 0, result.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_forked_child_leaves_its_parents_temporary_files_alone(tmp_path: Path) -> None:
    result = run_python(
        f"""
        import os
        from bidastereo.io import AtomicFile

        output = AtomicFile({str(tmp_path / "frame.npy")!r})
        output.open()
        child = os.fork()
        if child == 0:
            raise SystemExit(0)  # a normal exit: the child's exit handlers run
        os.waitpid(child, 0)
        assert output.temporary_path.is_file(), "the child deleted its parent's temporary file"
        output.temporary_path.write_bytes(b"done")
        output.commit()
        """
    )
    assert result.returncode == 0, result.stderr
    assert [path.name for path in tmp_path.iterdir()] == ["frame.npy"]
