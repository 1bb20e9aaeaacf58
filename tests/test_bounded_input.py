"""Issue 30, input: only regular files are read as protocols and rig files (not /dev/zero,
/dev/urandom, a FIFO, a folder), at most 1 MB, checked before and while reading; anything else
is one line and exit 2, never a traceback or a hang. A UTF-8 byte-order mark is accepted."""

import os
import sys

import pytest

from labflux import safefile
from labflux.cli import main
from labflux.tomlfile import read_toml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
QUICKSTART = os.path.join(ROOT, "protocols", "quickstart.toml")
SMALL = """name = "small"
seed = 1
acquisition_s = 10
repeats = 1
[[setup]]
hole_diameter_mm = 6.4
grain_diameter_mm = 0.91
[[sweep]]
kind = "unvibrated"
"""
MAX_TOML_BYTES = 1_000_000  #: the limit the issue asks for (labflux.tomlfile.MAX_TOML_BYTES)
needs_dev = pytest.mark.skipif(not os.path.exists("/dev/zero") or sys.platform == "win32", reason="POSIX devices")


def _refused(capsys, argv, *words):
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def fifo(tmp_path):
    path = tmp_path / "p.toml"
    os.mkfifo(path)
    return path


@needs_dev
@pytest.mark.timeout(30)
@pytest.mark.parametrize("device", ["/dev/zero", "/dev/urandom"])
def test_a_device_as_the_protocol_is_refused_in_one_line(tmp_path, capsys, device):
    _refused(capsys, ["run", device, "--out", str(tmp_path / "out")], device, "a device", "not a regular file")
    assert not (tmp_path / "out").exists()  # nothing begun


@pytest.mark.timeout(30)  # an open() of a FIFO with no writer blocks forever: this must not
def test_a_fifo_as_the_protocol_is_refused_without_hanging(tmp_path, capsys, fifo):
    _refused(capsys, ["run", str(fifo), "--out", str(tmp_path / "out")], "FIFO", "not a regular file")


def test_a_folder_as_the_protocol_is_refused_in_one_line(tmp_path, capsys):
    (tmp_path / "d.toml").mkdir()
    _refused(capsys, ["run", str(tmp_path / "d.toml"), "--out", str(tmp_path / "out")], "is a folder")


def test_a_protocol_over_the_size_limit_is_refused_before_it_is_read(tmp_path, capsys):
    big = tmp_path / "big.toml"
    big.write_text(SMALL + "# " + "x" * MAX_TOML_BYTES + "\n")
    _refused(capsys, ["run", str(big), "--out", str(tmp_path / "out")], "over 1 MB")


def test_a_file_that_grows_past_the_limit_while_read_is_refused(tmp_path, monkeypatch):
    """The size is checked while reading too: a file whose stat said small but whose bytes go on
    (it grew after the stat) is read to the limit and one byte more, then refused."""
    path = tmp_path / "p.toml"
    path.write_bytes(b"#" * 5000)
    real_stat = os.stat

    def small_stat(p, *args, **kw):
        st = real_stat(p, *args, **kw)
        if str(p) != str(path):
            return st
        return os.stat_result((st.st_mode, st.st_ino, st.st_dev, st.st_nlink, st.st_uid, st.st_gid, 10,
                               st.st_atime, st.st_mtime, st.st_ctime))

    monkeypatch.setattr(safefile.os, "stat", small_stat)
    with pytest.raises(safefile.FileTooLarge) as exc:
        safefile.read_regular(path, 100)
    assert exc.value.size_bytes == 101  # read at most limit + 1 bytes


@needs_dev
@pytest.mark.timeout(30)
@pytest.mark.parametrize("backend", ["sim", "hardware"])
def test_a_device_or_a_fifo_as_the_rig_file_is_refused_in_one_line(tmp_path, capsys, fifo, backend):
    proto = tmp_path / "small.toml"
    proto.write_text(SMALL)
    for rig, word in (("/dev/zero", "a device"), (str(fifo), "FIFO")):
        line = _refused(capsys, ["run", str(proto), "--backend", backend, "--rig", rig, "--out", str(tmp_path / "o")],
                        rig, word)
        assert "rig file" in line


def test_a_rig_file_over_the_size_limit_is_refused(tmp_path, capsys):
    proto = tmp_path / "small.toml"
    proto.write_text(SMALL)
    rig = tmp_path / "rig.toml"
    rig.write_text("# " + "x" * (MAX_TOML_BYTES + 10) + "\n")
    _refused(capsys, ["run", str(proto), "--rig", str(rig), "--out", str(tmp_path / "o")], "rig file", "over 1 MB")


def test_a_byte_order_mark_at_the_start_of_a_toml_file_is_accepted(tmp_path, capsys):
    proto = tmp_path / "bom.toml"
    proto.write_bytes(b"\xef\xbb\xbf" + SMALL.encode())
    assert read_toml(proto, "protocol file")["name"] == "small"
    rig = tmp_path / "rig.toml"
    rig.write_bytes(b"\xef\xbb\xbf[quality]\nmodel_factor = 3\n")
    rc = main(["run", str(proto), "--rig", str(rig), "--out", str(tmp_path / "out"), "--quiet"])
    assert rc == 0, capsys.readouterr().err


def test_what_stands_where_a_file_was_named_is_said_by_its_kind(tmp_path, fifo):
    """The one-line refusal names what is there instead of a file: a FIFO, a socket, a folder."""
    import socket
    import stat

    with pytest.raises(safefile.NotRegularFile) as got:
        safefile.read_regular(fifo, 1000)
    assert got.value.kind == "a FIFO (a named pipe)" and str(got.value).endswith("a FIFO (a named pipe), not a regular file")
    sock_path = tmp_path / "s"
    with socket.socket(socket.AF_UNIX) as sock:
        sock.bind(str(sock_path))
        with pytest.raises(safefile.NotRegularFile) as got:
            safefile.read_regular(sock_path, 1000)
    assert got.value.kind == "a socket"
    assert safefile.file_kind(stat.S_IFREG | 0o644) == "a regular file"
    assert safefile.file_kind(stat.S_IFLNK | 0o777) == "not a file"


def test_a_file_of_exactly_the_limit_is_read_and_one_byte_more_is_refused(tmp_path):
    path = tmp_path / "p.toml"
    path.write_bytes(b"x" * 64)
    assert safefile.read_regular(path, 64) == b"x" * 64
    with pytest.raises(safefile.FileTooLarge) as got:
        safefile.read_regular(path, 63)
    assert (got.value.size_bytes, got.value.limit_bytes) == (64, 63)


@pytest.mark.timeout(30)
def test_a_fifo_put_in_place_between_the_check_and_the_open_is_refused_naming_the_file(tmp_path, fifo, monkeypatch):
    regular = tmp_path / "regular.toml"
    regular.write_text("name = 'x'\n")
    real_stat = os.stat
    monkeypatch.setattr(safefile.os, "stat", lambda p, *a, **k: real_stat(regular if str(p) == str(fifo) else p))
    with pytest.raises(safefile.NotRegularFile) as got:
        safefile.read_regular(fifo, 1000)
    assert got.value.kind == "a FIFO (a named pipe)" and str(got.value).startswith(f"{fifo}: ")
