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
