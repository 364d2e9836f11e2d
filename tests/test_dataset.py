"""The on-disk contract: names, records, atomic writes, image round trips, full disk."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest
from disks import fill, small_disk
from hypothesis import given
from hypothesis import strategies as st

from enroll import dataset
from enroll.dataset import (
    CameraRecord,
    ObjectDir,
    ObjectRecord,
    SequenceRecord,
    ViewRecord,
    list_objects,
    matrix_rows,
    read_png,
    validate_object_name,
    write_png,
)
from enroll.devices.base import Intrinsics
from enroll.errors import InvalidInputError, StorageError


@pytest.mark.parametrize("name", ["epsom_salts", "hand-weight", "A1", "x" * 64])
def test_good_names(name: str) -> None:
    assert validate_object_name(name) == name


@pytest.mark.parametrize(
    "name", ["", "..", "../x", "a/b", "a\\b", "-x", "_x", "a b", ".hidden", "x" * 65, "ü", "a\n"]
)
def test_bad_names(name: str) -> None:
    with pytest.raises(InvalidInputError, match="invalid object name"):
        validate_object_name(name)


@given(st.text(max_size=80))
def test_accepted_names_stay_inside_the_root(name: str) -> None:
    try:
        validate_object_name(name)
    except InvalidInputError:
        return
    root = Path("/r")
    assert (root / name).parent == root and name not in (".", "..")


def _record() -> SequenceRecord:
    intr = Intrinsics(64, 48, 60.0, 61.0, 31.5, 23.5)
    views = tuple(
        ViewRecord(
            i, 0.3 * i, 10.0 + i, f"color/{i:03d}.png", f"depth/{i:03d}.png", f"mask/{i:03d}.png"
        )
        for i in range(3)
    )
    T = matrix_rows(np.eye(4))
    return SequenceRecord(
        True, CameraRecord.from_intrinsics(intr, 0.000125), T, {"camera": {"backend": "x"}}, views
    )


def test_sequence_record_round_trips_through_json(tmp_path: Path) -> None:
    obj = ObjectDir(tmp_path, "thing")
    seq = obj.sequence(0)
    seq.path.mkdir(parents=True)
    rec = _record()
    seq.write_record(rec)
    back = seq.record()
    assert back == rec
    assert back.camera.intrinsics == Intrinsics(64, 48, 60.0, 61.0, 31.5, 23.5)
    np.testing.assert_array_equal(back.T_cam_table_array, np.eye(4))


def _write_views(seq_path: Path, rec: SequenceRecord) -> None:
    """Tiny stand-ins for the image files `rec` lists (their existence is what is checked)."""
    img = np.zeros((4, 4), np.uint8)
    for name in [*rec.background.values()] + [
        f for v in rec.views for f in (v.color, v.depth, v.mask)
    ]:
        write_png(seq_path / name, img)


def _complete_sequence(obj: ObjectDir, index: int) -> Path:
    part = obj.partial(index)
    part.path.mkdir(parents=True)
    part.write_record(_record())
    _write_views(part.path, _record())
    return obj.commit_partial(index).path


def test_only_renamed_complete_sequences_count(tmp_path: Path) -> None:
    obj = ObjectDir(tmp_path, "thing")
    obj.write_record(ObjectRecord("thing", 1))
    part = obj.partial(0)
    part.path.mkdir(parents=True)
    part.write_record(_record())
    _write_views(part.path, _record())
    assert obj.sequences() == []  # a .partial folder is never complete
    obj.commit_partial(0)
    assert [s.index for s in obj.sequences()] == [0]
    assert not part.path.exists()
    assert [o.name for o in list_objects(tmp_path)] == ["thing"]


@pytest.mark.parametrize(
    "damage, phrase",
    [
        (lambda p: (p / "color" / "001.png").unlink(), "missing file .*color/001.png"),
        (lambda p: (p / "background" / "depth.png").unlink(), "missing file .*depth.png"),
        (lambda p: (p / "sequence.json").write_text('{"complete": true, "vi'), "cannot read"),
        (lambda p: (p / "sequence.json").unlink(), "missing file .*sequence.json"),
        (lambda p: _drop_key(p / "sequence.json", "camera"), "sequence.json .* no 'camera'"),
        (
            lambda p: (p / "sequence.json").write_text("[1, 2]"),
            "sequence.json is not a valid sequence record",
        ),
    ],
)
def test_a_damaged_sequence_is_an_error_naming_the_file_not_left_out(
    tmp_path: Path, damage, phrase: str
) -> None:
    obj = ObjectDir(tmp_path, "thing")
    obj.write_record(ObjectRecord("thing", 1))
    _complete_sequence(obj, 0)
    damage(_complete_sequence(obj, 1))
    assert obj.sequence(0).is_complete and not obj.sequence(1).is_complete
    with pytest.raises(StorageError, match=f"seq_001 of thing is damaged: .*{phrase}"):
        obj.sequences()
    scan = obj.scan()
    assert [s.index for s in scan.complete] == [0]
    assert [s.index for s, _ in scan.damaged] == [1]


def _drop_key(f: Path, key: str) -> None:
    import json

    d = json.loads(f.read_text())
    del d[key]
    f.write_text(json.dumps(d))


@pytest.mark.parametrize(
    "field, value", [("class_id", "7"), ("class_id", 1.5), ("class_id", True), ("sequences", None)]
)
def test_an_object_record_with_a_field_of_the_wrong_type_is_refused(
    tmp_path: Path, field: str, value: object
) -> None:
    import json

    obj = ObjectDir(tmp_path, "thing")
    obj.write_record(ObjectRecord("thing", 1))
    d = json.loads((obj.path / "object.json").read_text())
    d[field] = value
    (obj.path / "object.json").write_text(json.dumps(d))
    with pytest.raises(StorageError, match=f"object.json is not a valid object record: {field}"):
        obj.record()


def test_png_round_trips_rgb_depth_and_mask(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    depth = rng.integers(0, 65536, (48, 64), dtype=np.uint16)
    mask = (rng.random((48, 64)) > 0.5).astype(np.uint8) * 255
    for name, img in [("c.png", rgb), ("d.png", depth), ("m.png", mask)]:
        write_png(tmp_path / "sub" / name, img)
        back = read_png(tmp_path / "sub" / name)
        assert back.dtype == img.dtype
        np.testing.assert_array_equal(back, img)


def test_full_disk_keeps_the_old_file(tmp_path: Path) -> None:
    """On a really full disk (a tmpfs) a write is a StorageError and the old file survives whole."""
    with small_disk(tmp_path, 256) as disk:
        old = np.full((64, 64), 7, np.uint8)
        write_png(disk / "x.png", old)
        dataset.write_json(disk / "x.json", {"a": 1})
        fill(disk)
        noisy = np.random.default_rng(0).integers(0, 65536, (256, 256), dtype=np.uint16)
        with pytest.raises(StorageError, match="No space left"):
            write_png(disk / "x.png", noisy)
        with pytest.raises(StorageError, match="No space left"):
            dataset.write_json(disk / "x.json", {"a": "b" * 1_000_000})
        np.testing.assert_array_equal(read_png(disk / "x.png"), old)
        assert dataset.read_json(disk / "x.json") == {"a": 1}
        assert not [p for p in disk.iterdir() if p.name.startswith(".enroll-tmp-")]


def test_atomic_writes_keep_the_usual_file_mode(tmp_path: Path) -> None:
    """A new file gets what open() would give (0666 less the umask), a rewritten one keeps its
    mode: mkstemp's 0600 would hide a lab's shared dataset from its other users."""
    old = os.umask(0o022)
    try:
        dataset.write_json(tmp_path / "a.json", {"a": 1})
        assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o644
        (tmp_path / "a.json").chmod(0o664)
        dataset.write_json(tmp_path / "a.json", {"a": 2})
        assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o664
    finally:
        os.umask(old)
