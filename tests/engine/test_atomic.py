import pytest

from intus.engine.atomic import atomic_path, write_text_atomic


def test_atomic_write_replaces_and_keeps_old_on_failure(tmp_path):
    target = tmp_path / "sub" / "data.nii.gz"
    write_text_atomic(target, "one")
    assert target.read_text() == "one"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            assert tmp.name.endswith(".nii.gz") and tmp.parent == target.parent
            tmp.write_text("half-written")
            raise RuntimeError("disk full")
    assert target.read_text() == "one"
    assert sorted(p.name for p in target.parent.iterdir()) == ["data.nii.gz"]


def test_new_files_honour_the_umask_and_overwrites_keep_the_mode(tmp_path):
    """Not mkstemp's private 0600: a new file gets 0o666 & ~umask, an overwritten one its mode."""
    import os
    import stat

    from intus.engine.atomic import atomic_dir, current_umask, write_bytes_atomic

    def mode(p):
        return stat.S_IMODE(os.stat(p).st_mode)

    old = os.umask(0o022)
    try:
        assert current_umask() == 0o022
        write_text_atomic(tmp_path / "new.txt", "a")
        assert mode(tmp_path / "new.txt") == 0o644
        os.umask(0o027)
        assert current_umask() == 0o027
        write_bytes_atomic(tmp_path / "group.bin", b"b")
        assert mode(tmp_path / "group.bin") == 0o640
        target = tmp_path / "kept.txt"
        target.write_text("x")
        os.chmod(target, 0o664)
        write_text_atomic(target, "y")  # umask 027 would give 0640: the file's own mode wins
        assert mode(target) == 0o664 and target.read_text() == "y"
        os.chmod(target, 0o600)
        write_text_atomic(target, "z")
        assert mode(target) == 0o600
        with atomic_dir(tmp_path / "out") as d:
            (d / "f").write_text("1")
        assert mode(tmp_path / "out") == 0o750
    finally:
        os.umask(old)
