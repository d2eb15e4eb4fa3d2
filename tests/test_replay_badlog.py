"""``kfsitl replay`` on bad logs: every one ends with exit 2 and one ``kfsitl: error:`` line naming the problem.

Table-driven over damage made from a real log (../shared/data/ulog/, skipped when absent): truncations at
several byte offsets (inside the file header, inside the first message header, in the definitions, in the
data, one byte short), flipped bytes (the magic, a message type, a message size), an empty file, a text
file, a missing file and a log whose IMU topics were removed. None of the offsets falls on a message
boundary (checked), so each is a damaged file, not a shorter valid one.
"""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]
LOG = ROOT / ".." / "shared" / "data" / "ulog" / "pyulog_sample_log_small_cubeorange.ulg"
needs_log = pytest.mark.skipif(not LOG.is_file(), reason=f"shared PX4 log not present: {LOG}")


def _message_offsets(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, type byte, size) of every message after the 16-byte header."""
    out, off = [], 16
    while off < len(data):
        size, kind = struct.unpack_from("<HB", data, off)
        out.append((off, kind, size))
        off += 3 + size
    return out


def _truncate(n):
    return lambda d: d[:n(d)]


def _flip(at):
    def f(d):
        b = bytearray(d)
        i = at(d)
        b[i] ^= 0xFF
        return bytes(b)
    return f


def _first(kind: bytes, field: int):
    """The byte ``field`` (0, 1: size; 2: type) of the first message of ``kind`` after 20 % of the file."""
    def at(d):
        start = len(d) // 5
        for off, k, _ in _message_offsets(d):
            if off >= start and k == kind[0]:
                return off + field
        raise AssertionError("no such message")
    return at


CASES = {
    "empty": (lambda d: b"", "empty file"),
    "text": (lambda d: b"this is a text file, not a flight log\n" * 20, "not a ULog file"),
    "cut_in_header": (_truncate(lambda d: 10), "not a ULog file"),
    "cut_in_first_message_header": (_truncate(lambda d: 17), "truncated ULog"),
    "cut_in_definitions": (_truncate(lambda d: 2000), "truncated ULog"),
    "cut_in_data": (_truncate(lambda d: len(d) // 2 + 1), "truncated ULog"),
    "cut_one_byte_short": (_truncate(lambda d: len(d) - 1), "truncated ULog"),
    "flip_magic": (_flip(lambda d: 0), "not a ULog file"),
    "flip_data_type": (_flip(_first(b"D", 2)), "corrupt ULog"),
    "flip_data_size_high": (_flip(_first(b"D", 1)), "ULog"),
}


@needs_log
@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_log_is_one_error_line_and_exit_2(tmp_path, capsys, case):
    damage, expect = CASES[case]
    data = LOG.read_bytes()
    bad = damage(data)
    if case.startswith("cut_") and len(bad) > 16:
        assert len(bad) not in {off for off, _, _ in _message_offsets(data)}, "offset on a message boundary"
    path = tmp_path / f"{case}.ulg"
    path.write_bytes(bad)
    rc = main(["replay", str(path), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("kfsitl: error: "), err
    assert expect in err[0] and str(path) in err[0], err[0]
    assert not (tmp_path / "out" / "compare.json").exists()


def test_missing_log_is_one_error_line(tmp_path, capsys):
    path = tmp_path / "nope.ulg"
    rc = main(["replay", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no such file" in err[0] and str(path) in err[0]


@needs_log
def test_log_without_imu_is_one_error_line(tmp_path, capsys):
    """A well-formed ULog whose IMU topics were dropped (rewritten with pyulog's own writer)."""
    import contextlib
    import io

    from pyulog import ULog

    with contextlib.redirect_stdout(io.StringIO()):
        u = ULog(str(LOG))
    u._data_list = [d for d in u.data_list if d.name not in ("sensor_combined", "vehicle_imu")]
    path = tmp_path / "no_imu.ulg"
    u.write_ulog(str(path))
    rc = main(["replay", str(path), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no IMU data" in err[0], err


@needs_log
def test_bad_params_file_is_one_error_line(tmp_path, capsys):
    p = tmp_path / "p.params"
    p.write_text("EKF2_GPS_DELAY 110\nEKF2_NOT_A_THING 3\n")
    rc = main(["replay", str(LOG), "--params", str(p), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "line 2" in err[0] and "EKF2_NOT_A_THING" in err[0], err


@needs_log
def test_window_past_the_end_of_the_log_is_one_error_line(tmp_path, capsys):
    rc = main(["replay", str(LOG), "--from", "30", "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--from 30" in err[0], err
