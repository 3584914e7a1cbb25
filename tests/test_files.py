"""Where outputs go (nnsynth_spec/files.py): a regular file (or none yet) is replaced whole; a device,
FIFO, socket or open descriptor is written in place and stays what it was; a link is followed and
kept; a folder is refused; ``-o -`` is the command's standard output."""

from __future__ import annotations

import io
import os
import socket
import stat
import threading
from pathlib import Path

import pytest

from nnsynth_spec.cli import check_output_file, main
from nnsynth_spec.diagnostics import InputFileError
from nnsynth_spec.files import atomic_write, atomic_write_text, discard, output_target

from .test_certificate import toy_certificate

posix_only = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="FIFOs, devices and sockets are POSIX")
proc_fds = pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="/proc/self/fd is Linux's")


def _reader(path: Path) -> tuple[threading.Thread, list[str]]:
    """A thread that opens ``path`` for reading and keeps what it read."""
    got: list[str] = []

    def read() -> None:
        with open(path, encoding="utf-8") as fh:
            got.append(fh.read())

    thread = threading.Thread(target=read, daemon=True)
    thread.start()
    return thread, got


def _dot_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_a_regular_file_is_replaced_whole(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("the previous output\n")
    before = target.stat().st_ino
    atomic_write_text(target, "the new output\n")
    assert target.read_text() == "the new output\n" and target.stat().st_ino != before  # renamed into place
    assert stat.S_ISREG(target.lstat().st_mode) and _dot_files(tmp_path) == []


def test_an_interrupted_write_leaves_the_previous_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("the previous output\n")

    def broken(fh):
        fh.write("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, broken, binary=False)
    assert target.read_text() == "the previous output\n" and _dot_files(tmp_path) == []


@posix_only
def test_a_fifo_is_written_in_place_and_stays_a_fifo(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    thread, got = _reader(fifo)
    atomic_write_text(fifo, "<testsuites/>\n")
    thread.join(10)
    assert got == ["<testsuites/>\n"]
    assert stat.S_ISFIFO(fifo.lstat().st_mode) and _dot_files(tmp_path) == []


def test_a_link_to_a_regular_file_keeps_the_link_and_replaces_the_file(tmp_path):
    (tmp_path / "real").mkdir()
    real = tmp_path / "real" / "report.html"
    real.write_text("old")
    link = tmp_path / "link.html"
    link.symlink_to(Path("real") / "report.html")  # relative, resolved from the link's folder
    atomic_write_text(link, "new")
    assert link.is_symlink() and os.readlink(link) == os.path.join("real", "report.html")
    assert real.read_text() == "new" and stat.S_ISREG(real.lstat().st_mode)
    assert _dot_files(tmp_path) == [] and _dot_files(tmp_path / "real") == []


def test_a_link_to_nothing_yet_creates_the_file_it_names(tmp_path):
    link = tmp_path / "link"
    link.symlink_to("made")
    atomic_write_text(link, "x")
    assert link.is_symlink() and (tmp_path / "made").read_text() == "x"


def test_a_chain_of_links_is_followed_and_a_loop_refused(tmp_path):
    (tmp_path / "file").write_text("old")
    (tmp_path / "b").symlink_to("file")
    (tmp_path / "a").symlink_to("b")
    atomic_write_text(tmp_path / "a", "new")
    assert (tmp_path / "a").is_symlink() and (tmp_path / "b").is_symlink()
    assert (tmp_path / "file").read_text() == "new"
    (tmp_path / "loop").symlink_to("loop")
    with pytest.raises(OSError):
        atomic_write_text(tmp_path / "loop", "x")


@posix_only
def test_a_link_to_a_fifo_writes_through_it(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    link = tmp_path / "link"
    link.symlink_to(fifo)
    thread, got = _reader(fifo)
    atomic_write_text(link, "through the link\n")
    thread.join(10)
    assert got == ["through the link\n"]
    assert link.is_symlink() and stat.S_ISFIFO(fifo.lstat().st_mode)


@proc_fds
def test_a_link_to_an_open_descriptor_writes_to_it(tmp_path):
    """``report -o link`` with link -> /proc/self/fd/N: the bytes reach the descriptor's reader."""
    r, w = os.pipe()
    try:
        link = tmp_path / "link"
        link.symlink_to(f"/proc/self/fd/{w}")
        assert output_target(link).kind == "fd" and output_target(f"/dev/fd/{w}").fd == w
        atomic_write_text(link, "to the pipe\n")
        assert os.read(r, 100) == b"to the pipe\n" and link.is_symlink()
        os.fstat(w)  # the process's own descriptor is still open: only a copy was closed
    finally:
        os.close(r)
        os.close(w)


@posix_only
@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0,
                    reason="making a device node (mknod) needs root")
def test_a_device_node_stays_a_device(tmp_path):
    null = tmp_path / "null"
    os.mknod(null, stat.S_IFCHR | 0o666, os.makedev(1, 3))  # a /dev/null of the test's own
    atomic_write_text(null, "into the void\n")
    atomic_write(null, lambda fh: fh.write(b"\x00\x01"), binary=True)
    mode = null.lstat().st_mode
    assert stat.S_ISCHR(mode) and null.lstat().st_rdev == os.makedev(1, 3)
    assert _dot_files(tmp_path) == []
    link = tmp_path / "link"
    link.symlink_to(null)
    atomic_write_text(link, "through a link\n")
    assert link.is_symlink() and stat.S_ISCHR(null.lstat().st_mode)


@posix_only
def test_a_unix_socket_is_connected_to(tmp_path):
    path = tmp_path / "sock"
    got: list[bytes] = []
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as server:
        server.bind(str(path))
        server.listen(1)

        def serve() -> None:
            conn, _ = server.accept()
            with conn:
                got.append(b"".join(iter(lambda: conn.recv(1 << 16), b"")))

        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        atomic_write_text(path, "over the socket\n")
        thread.join(10)
    assert got == [b"over the socket\n"] and stat.S_ISSOCK(path.lstat().st_mode)


def test_a_folder_is_refused(tmp_path):
    with pytest.raises(IsADirectoryError):
        atomic_write_text(tmp_path, "x")
    link = tmp_path / "to-folder"
    link.symlink_to(tmp_path)
    with pytest.raises(IsADirectoryError):
        atomic_write_text(link, "x")


@posix_only
def test_discard_removes_only_a_regular_file(tmp_path):
    fifo, real, link = tmp_path / "pipe", tmp_path / "real", tmp_path / "link"
    os.mkfifo(fifo)
    real.write_text("old report")
    link.symlink_to(real)
    discard(fifo)
    discard(link)
    discard(tmp_path / "nothing")
    assert stat.S_ISFIFO(fifo.lstat().st_mode) and link.is_symlink() and not real.exists()


@posix_only
def test_check_output_file_follows_the_same_rule(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    check_output_file(fifo, "--junit")  # accepted, and not opened (that would wait for a reader)
    (tmp_path / "link").symlink_to(fifo)
    check_output_file(tmp_path / "link", "--junit")
    with pytest.raises(InputFileError, match="is a folder"):
        check_output_file(tmp_path, "--junit")
    if os.path.isdir("/proc/self/fd"):
        r, w = os.pipe()
        try:
            check_output_file(Path(f"/proc/self/fd/{w}"), "--junit")
            with pytest.raises(InputFileError, match="not open for writing") as info:
                check_output_file(Path(f"/proc/self/fd/{r}"), "--junit")
            assert info.value.code == "E010"
        finally:
            os.close(r)
            os.close(w)


# ---------------------------------------------------------------------------------------------
# the command line: -o - is standard output, --junit takes a FIFO


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """A certificate of the 2-d toy, its model and spec (tests/test_certificate.py)."""
    cert, _, mp, sp = toy_certificate(tmp_path_factory.mktemp("files"), refine=1, samples=200, seed=1)
    return cert, mp, sp


def _main(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    code = main([str(a) for a in argv], out=out, err=err)
    return code, out.getvalue(), err.getvalue()


def test_report_markdown_to_standard_output(toy, tmp_path):
    cert, _, _ = toy
    code, out, err = _main(["report", cert, "--markdown", "-o", "-", "--trajectories", "2"])
    assert code == 0, err
    assert out.startswith("#") and "verdict" in out.lower() and not (Path("-")).exists()
    code, again, _ = _main(["report", cert, "--markdown", "-o", tmp_path / "r.md", "--trajectories", "2"])
    assert code == 0 and (tmp_path / "r.md").read_text() == out  # the same document as the file gets


def test_report_html_to_standard_output_prints_the_page_alone(toy):
    cert, _, _ = toy
    code, out, err = _main(["report", cert, "-o", "-", "--trajectories", "2"])
    assert code == 0, err
    assert out.lstrip().lower().startswith("<!doctype html") and out.rstrip().endswith("</html>")


def test_export_to_standard_output(toy, tmp_path):
    _, mp, sp = toy
    code, out, err = _main(["export", mp, sp, "-o", "-"])
    assert code == 0, err
    assert out.startswith("// nnsynth") and "@type: MDP" in out
    assert err.startswith("standard output: MDP with") and "check:" in err  # what was written: stderr
    assert _main(["export", mp, sp, "-o", tmp_path / "x.drn"])[0] == 0
    assert (tmp_path / "x.drn").read_text() == out
    code, _, err = _main(["export", mp, sp, "--format", "prism", "-o", "-"])
    assert code == 2 and "E011" in err and "two files" in err


def test_junit_is_not_standard_output_but_may_be_a_fifo(toy, tmp_path, monkeypatch):
    cert, _, _ = toy
    monkeypatch.chdir(cert.parent.parent)  # verify reads files below the current folder
    code, _, err = _main(["verify", cert, "--junit", "-"])
    assert code == 2 and "E011" in err and "standard output" in err and not Path("-").exists()
    if not hasattr(os, "mkfifo"):
        return
    fifo = tmp_path / "junit"
    os.mkfifo(fifo)
    thread, got = _reader(fifo)
    code, out, err = _main(["verify", cert, "--junit", fifo])
    thread.join(10)
    assert code in (0, 1), err
    assert got and got[0].startswith("<?xml") and "<testsuite" in got[0]
    assert stat.S_ISFIFO(fifo.lstat().st_mode)
