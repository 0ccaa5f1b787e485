"""aircap.sim_sitl.autopilots: a runnable copy of the real PX4 folder, whose module links may
arrive as small text files (no real PX4 needed here)."""

import os
import stat

import pytest

from aircap.sim_sitl.autopilots import autopilots_dir, main, runnable_px4_copy


def _fake_px4(root):
    b = root / "bin"
    b.mkdir(parents=True)
    (b / "px4").write_bytes(b"\x7fELF fake")
    (b / "px4").chmod(0o555)
    for name in ("px4-param", "px4-commander"):
        (b / name).write_text("px4")  # a link that lost its link-ness in a copy
        (b / name).chmod(0o444)
    (b / "px4-alias.sh").write_text("alias param='px4-param'\n")
    (b / "px4-other").write_text("not a link target at all\n" * 5)
    (root / "etc").mkdir()
    (root / "start.sh").write_text("#!/bin/sh\n")
    for p in (b, root / "etc", root):
        p.chmod(0o555)


def test_the_copy_restores_the_module_links(tmp_path):
    src, dst = tmp_path / "src", tmp_path / "dst"
    _fake_px4(src)
    assert runnable_px4_copy(src, dst) == 2
    for name in ("px4-param", "px4-commander"):
        f = dst / "bin" / name
        assert f.is_symlink() and os.readlink(f) == "px4"
    assert not (dst / "bin" / "px4-alias.sh").is_symlink()
    assert not (dst / "bin" / "px4-other").is_symlink()  # only "px4" stubs become links
    assert (dst / "bin" / "px4").stat().st_mode & stat.S_IXUSR
    assert dst.stat().st_mode & stat.S_IWUSR  # writable: the copy can be removed
    assert runnable_px4_copy(src, dst) == 0  # again: nothing left to restore
    for p in (src / "bin", src / "etc", src):
        p.chmod(0o755)


def test_a_missing_px4_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="bin/px4"):
        runnable_px4_copy(tmp_path / "nothing", tmp_path / "dst")
    assert main(["copy", str(tmp_path / "nothing"), str(tmp_path / "d")]) == 1
    assert "bin/px4 missing" in capsys.readouterr().err
    assert main(["bogus"]) == 2


def test_the_folder_comes_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("AIRCAP_AUTOPILOTS", str(tmp_path))
    assert autopilots_dir() == tmp_path
    monkeypatch.delenv("AIRCAP_AUTOPILOTS")
    assert autopilots_dir(tmp_path / "repo") == tmp_path / "shared" / "autopilots"
