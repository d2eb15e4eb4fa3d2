"""tools/check_identical.py compare: byte-for-byte, first differing offset and CSV row, exit 1 on a difference."""

from tools.check_identical import FILES, compare


def _case(root, name, est=b"t_us,q0\n0,1.0\n10000,0.5\n"):
    d = root / name
    d.mkdir(parents=True)
    (d / "estimate.csv").write_bytes(est)
    (d / "truth.csv").write_bytes(b"t_us,q0\n0,1.0\n")
    (d / "telemetry.tlog").write_bytes(bytes(range(64)))
    return d


def test_identical_directories_pass(tmp_path, capsys):
    _case(tmp_path / "a", "eskf")
    _case(tmp_path / "b", "eskf")
    assert compare(tmp_path / "a", tmp_path / "b") == 0
    out = capsys.readouterr().out
    assert out.count("identical") == len(FILES) + 1 and "all identical" in out


def test_one_differing_byte_is_found_and_fails(tmp_path, capsys):
    _case(tmp_path / "a", "eskf")
    _case(tmp_path / "b", "eskf", est=b"t_us,q0\n0,1.0\n10000,0.6\n")
    assert compare(tmp_path / "a", tmp_path / "b") == 1
    out = capsys.readouterr().out
    assert "estimate.csv    DIFFERENT: differ at byte 22" in out and "row 2" in out and "10000,0.6" in out
    assert "1 file(s) differ" in out


def test_a_missing_file_fails(tmp_path, capsys):
    _case(tmp_path / "a", "eskf")
    (_case(tmp_path / "b", "eskf") / "telemetry.tlog").unlink()
    assert compare(tmp_path / "a", tmp_path / "b") == 1
    assert "missing" in capsys.readouterr().out
