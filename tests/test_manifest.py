"""Manifests: the three formats, key/subject derivation, duplicates, hostile keys."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from facesynth.errors import ConfigError
from facesynth.manifest import read_manifest
from facesynth.paths import safe_join, safe_relpath


def test_csv_with_header(tmp_path):
    (tmp_path / "m.csv").write_text(
        "path,subject,landmarks,face_x,face_y,face_w,face_h,quality\n"
        "alice/a1.jpg,,lm/a1.pts,10,20,30,40,good\n"
        "/abs/bob/b1.png,Bob,,,,,,\n")
    items = read_manifest(tmp_path / "m.csv")
    a, b = items
    assert a.key == "alice/a1" and a.subject == "alice" and a.path == tmp_path / "alice" / "a1.jpg"
    assert a.landmarks == tmp_path / "lm" / "a1.pts" and a.box == (10.0, 20.0, 30.0, 40.0)
    assert a.extra == {"quality": "good"}
    assert b.path == __import__("pathlib").Path("/abs/bob/b1.png") and b.subject == "Bob" and b.box is None
    assert b.key == "abs/bob/b1"


def test_tsv_and_root_and_key_column(tmp_path):
    (tmp_path / "m.tsv").write_text("key\tpath\nk1\tx/1.jpg\nk2\tx/2.jpg\n")
    items = read_manifest(tmp_path / "m.tsv", root=tmp_path / "data")
    assert [i.key for i in items] == ["k1", "k2"]
    assert items[0].path == tmp_path / "data" / "x" / "1.jpg" and items[0].subject == "x"


def test_plain_list_with_comments(tmp_path):
    (tmp_path / "list.txt").write_text("# my images\nA/1.jpg\n\n  B/2.jpg  \n# end\n")
    items = read_manifest(tmp_path / "list.txt")
    assert [(i.key, i.subject) for i in items] == [("A/1", "A"), ("B/2", "B")]


def test_ijba_metadata_as_is(tmp_path):
    (tmp_path / "verify_metadata_1.csv").write_text(
        "TEMPLATE_ID,SUBJECT_ID,FILE,MEDIA_ID,SIGHTING_ID,FRAME,FACE_X,FACE_Y,FACE_WIDTH,FACE_HEIGHT\n"
        "1,100,img/5.jpg,5,11,,10,20,50,60\n"
        "1,100,frame/30_1.png,30,12,1,1,2,3,4\n"
        "2,100,img/5.jpg,5,11,,10,20,50,60\n")
    items = read_manifest(tmp_path / "verify_metadata_1.csv")
    assert [i.key for i in items] == ["img/5#11", "frame/30_1#12"]
    first = items[0]
    assert first.subject == "100" and first.box == (10.0, 20.0, 50.0, 60.0)
    assert first.extra["MEDIA_ID"] == "5" and first.extra["TEMPLATE_IDS"] == "1;2"


def test_duplicate_keys_listed(tmp_path):
    (tmp_path / "m.txt").write_text("a/1.jpg\na/1.png\nb/2.jpg\nb/2.jpg\n")
    with pytest.raises(ConfigError) as e:
        read_manifest(tmp_path / "m.txt")
    assert "duplicate keys" in str(e.value) and "a/1" in str(e.value) and "b/2" in str(e.value)


def test_csv_without_path_column(tmp_path):
    (tmp_path / "m.csv").write_text("file,subject\na.jpg,x\n")
    with pytest.raises(ConfigError, match="no 'path' column"):
        read_manifest(tmp_path / "m.csv")


def test_nul_byte_rejected(tmp_path):
    (tmp_path / "m.csv").write_text("path,key\na.jpg,bad\x00key\n")
    with pytest.raises(ConfigError, match="NUL"):
        read_manifest(tmp_path / "m.csv")


@pytest.mark.parametrize("key", ["../../x", "/etc/passwd", "a/../../b", "..", "", "a\\..\\..\\c",
                                 "ok/../../../../tmp/evil", "x\x00y"])
def test_hostile_keys_stay_inside(tmp_path, key):
    out = tmp_path / "out"
    p = safe_join(out, key + ".jpg")
    real = os.path.realpath(p)
    assert real.startswith(os.path.realpath(out) + os.sep)
    assert "\x00" not in str(p)


def test_safe_relpath_examples():
    assert safe_relpath("../../x") == "_/_/x"
    assert safe_relpath("/etc/passwd") == "etc/passwd"
    assert safe_relpath("Aaron_Eckhart/Aaron_Eckhart_0001") == "Aaron_Eckhart/Aaron_Eckhart_0001"


def test_symlink_escape_refused(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "link").symlink_to(tmp_path)
    with pytest.raises(ValueError, match="escapes"):
        safe_join(out, "link/../x")  # '..' is neutralised, but the symlink itself points outside


def test_safe_root_checks_each_folder_and_refuses_symlinked_ones(tmp_path):
    from facesynth.paths import SafeRoot

    out = tmp_path / "out"
    out.mkdir()
    (out / "link").symlink_to(tmp_path)
    root = SafeRoot(out)
    assert root.join("Aaron", "../a.jpg") == str(out / "Aaron" / "_" / "a.jpg")
    with pytest.raises(ValueError, match="escapes"):
        root.join("link", "x.jpg")
    with pytest.raises(ValueError, match="escapes"):
        root.join("link/deeper", "x.jpg")


def test_atomic_writes_are_readable_by_others_and_leave_no_temp_files(tmp_path):
    import os
    import stat

    from facesynth.io import TMP_PREFIX, atomic_write_bytes

    p = atomic_write_bytes(tmp_path / "a" / "b.bin", b"x" * 100000, fsync=False)
    assert p.read_bytes() == b"x" * 100000
    old = os.umask(0o022)
    try:
        q = atomic_write_bytes(tmp_path / "c.bin", b"y")
    finally:
        os.umask(old)
    assert stat.S_IMODE(q.stat().st_mode) == 0o644
    assert not list(tmp_path.rglob(TMP_PREFIX + "*"))


def test_written_manifest_reads_back_with_landmarks_and_boxes(tmp_path):
    from facesynth.manifest import Item, write_manifest

    items = [Item("a/1", tmp_path / "a" / "1.jpg", "A", landmarks=tmp_path / "a" / "1.pts", box=(1.5, 2.0, 30.0, 40.0)),
             Item("b:2", tmp_path / "b" / "2.jpg", "B")]
    back = read_manifest(write_manifest(items, tmp_path / "m.csv"))
    assert [(i.key, i.path, i.subject, i.landmarks, i.box) for i in back] == \
        [(i.key, i.path, i.subject, i.landmarks, i.box) for i in items]


def test_relative_paths_are_written_relative_to_the_manifests_folder(tmp_path, monkeypatch):
    """Paths given relative to the working folder are written relative to the manifest's folder,
    where `read_manifest` resolves them (a manifest written into a sub-folder finds its photos)."""
    from facesynth.manifest import Item, write_manifest

    photo = tmp_path / "out" / "images" / "a.jpg"
    photo.parent.mkdir(parents=True)
    photo.write_bytes(b"x")
    monkeypatch.chdir(tmp_path)
    m = write_manifest([Path("out/images/a.jpg")], Path("out/manifest.csv"))
    items = read_manifest(m)
    assert [it.path for it in items] == [photo] and items[0].key == "images/a"
    m2 = write_manifest([Item("k", Path("out/images/a.jpg"), "s")], Path("out/sub/m.csv"))
    assert read_manifest(m2)[0].path == photo
    m3 = write_manifest([photo], tmp_path / "elsewhere" / "m.csv")  # absolute: as it is
    assert read_manifest(m3)[0].path == photo and str(photo) in m3.read_text()
