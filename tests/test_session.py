"""Session reader: round trip, laziness, and one clear error per kind of bad input."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from pipeline.frames import look_at
from pipeline.rig import StereoRig, thesis_rig
from pipeline.session import (FORMAT, GroundTruthFruit, PoseSigma, SessionError, image_header, load_session,
                              read_ground_truth, validate_images, write_session)

W, H = 640, 480


def _image(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (H, W, 3), dtype=np.uint8)


def make_session(root, n_views=3, mono=False, ext="png"):
    """A small valid session: n views with left (and right) images, one with pose_sigma."""
    rig = thesis_rig()
    if mono:
        rig = StereoRig(left=rig.left, right=None)
    (root / "left").mkdir(parents=True, exist_ok=True)
    (root / "right").mkdir(exist_ok=True)
    views = []
    for k in range(n_views):
        vid = f"v{k:03d}"
        cv2.imwrite(str(root / f"left/{vid}.{ext}"), _image(k))
        entry = {"id": vid, "left": f"left/{vid}.{ext}", "stamp": 0.5 * k,
                 "world_T_left": look_at(np.array([0.1 * k, -1.0, 0.5]), np.array([0.0, 0.0, 0.5]))}
        if not mono:
            cv2.imwrite(str(root / f"right/{vid}.{ext}"), _image(100 + k))
            entry["right"] = f"right/{vid}.{ext}"
        if k == 1:
            entry["pose_sigma"] = PoseSigma(0.003, np.radians(0.1))
        views.append(entry)
    truth = [GroundTruthFruit("f00", np.array([0.1, 0.2, 0.5]), np.array([0.0445, 0.0445, 0.0375])),
             GroundTruthFruit("f01", np.array([-0.1, 0.3, 0.6]))]
    write_session(root, rig, views, truth)
    return rig, views, truth


def _edit(root, change):
    """Apply ``change(meta_dict)`` to session.yaml."""
    path = root / "session.yaml"
    meta = yaml.safe_load(path.read_text())
    change(meta)
    path.write_text(yaml.safe_dump(meta, sort_keys=False))


def test_round_trip(tmp_path):
    rig, views, truth = make_session(tmp_path)
    s = load_session(tmp_path)
    assert [v.id for v in s.views] == ["v000", "v001", "v002"] and len(s) == 3
    for v, orig in zip(s.views, views):
        np.testing.assert_allclose(v.world_T_left, orig["world_T_left"], atol=1e-12)
        assert v.stamp == orig["stamp"]
        assert v.left == tmp_path / orig["left"] and v.right == tmp_path / orig["right"]
    assert s.views[0].pose_sigma is None
    assert s.views[1].pose_sigma == PoseSigma(0.003, pytest.approx(np.radians(0.1)))
    np.testing.assert_allclose(s.rig.left.K, rig.left.K)
    np.testing.assert_allclose(s.rig.T, rig.T)
    assert s.view("v002") is s.views[2]
    with pytest.raises(KeyError, match="no view 'v999'"):
        s.view("v999")
    np.testing.assert_array_equal(s.views[1].load_left(), _image(1))  # PNG is lossless
    np.testing.assert_array_equal(s.views[1].load_right(), _image(101))
    gt = s.ground_truth()
    assert [f.id for f in gt] == ["f00", "f01"] and gt[1].semi_axes is None
    np.testing.assert_allclose(gt[0].center, truth[0].center)
    validate_images(s, show_progress=False)


def test_mono_and_jpeg(tmp_path):
    make_session(tmp_path, mono=True, ext="jpg")
    s = load_session(tmp_path)
    assert s.rig.right is None and s.views[0].right is None and s.views[0].load_right() is None
    assert s.views[0].load_left().shape == (H, W, 3)
    assert image_header(s.views[0].left) == ("jpeg", W, H, 8, 3)


def test_views_load_lazily(tmp_path, monkeypatch):
    make_session(tmp_path)
    calls = []
    real = cv2.imread
    monkeypatch.setattr(cv2, "imread", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    s = load_session(tmp_path)
    assert calls == []  # opening reads headers only
    s.views[2].load_left()
    assert calls == [str(tmp_path / "left/v002.png")]


def _expect(tmp_path, match_parts, check_images=True):
    with pytest.raises(SessionError) as info:
        load_session(tmp_path, check_images=check_images)
    msg = str(info.value)
    for part in match_parts:
        assert part in msg, f"{part!r} not in {msg!r}"
    return msg


def test_missing_session_yaml(tmp_path):
    make_session(tmp_path)
    (tmp_path / "session.yaml").unlink()
    _expect(tmp_path, [str(tmp_path / "session.yaml"), "not found"])


def test_missing_calibration(tmp_path):
    make_session(tmp_path)
    (tmp_path / "calibration.yaml").unlink()
    _expect(tmp_path, [str(tmp_path / "calibration.yaml"), "not found", "key 'calibration'"])


def test_broken_calibration_names_its_key(tmp_path):
    make_session(tmp_path)
    path = tmp_path / "calibration.yaml"
    path.write_text(path.read_text().replace("K1:", "K_1:"))
    _expect(tmp_path, [str(path), "key 'K1' is missing"])


def test_missing_image(tmp_path):
    make_session(tmp_path)
    (tmp_path / "right/v001.png").unlink()
    _expect(tmp_path, [str(tmp_path / "right/v001.png"), "view 'v001'", "key 'right'", "not found"])


@pytest.mark.parametrize("ext", ["png", "jpg"])
def test_garbage_image_at_open(tmp_path, ext):
    make_session(tmp_path, ext=ext)
    (tmp_path / f"left/v002.{ext}").write_bytes(b"\x00garbage bytes, not an image" * 10)
    _expect(tmp_path, [str(tmp_path / f"left/v002.{ext}"), "view 'v002'", "key 'left'", "unreadable image"])


@pytest.mark.parametrize("ext", ["png", "jpg"])
def test_truncated_image_at_load(tmp_path, ext):
    """A file whose header is intact but whose data is cut off passes the open-time check
    and fails, with the same kind of message, when loaded or validated."""
    make_session(tmp_path, ext=ext)
    path = tmp_path / f"left/v001.{ext}"
    path.write_bytes(path.read_bytes()[:300])
    s = load_session(tmp_path)
    with pytest.raises(SessionError) as info:
        validate_images(s, show_progress=False)
    msg = str(info.value)
    # cv2 may decode a truncated JPEG partly (grey fill); then the check passes, which is fine
    assert all(p in msg for p in (str(path), "view 'v001'", "key 'left'", "cannot be read"))


def test_garbage_image_without_header_check(tmp_path):
    make_session(tmp_path)
    (tmp_path / "left/v000.png").write_bytes(b"garbage")
    s = load_session(tmp_path, check_images=False)
    with pytest.raises(SessionError) as info:
        s.views[0].load_left()
    assert all(p in str(info.value) for p in (str(tmp_path / "left/v000.png"), "view 'v000'", "key 'left'"))


def test_image_size_mismatch(tmp_path):
    make_session(tmp_path)
    path = tmp_path / "left/v001.png"
    cv2.imwrite(str(path), np.zeros((240, 320, 3), np.uint8))
    _expect(tmp_path, [str(path), "view 'v001'", "key 'left'", "320×240", "640×480"])
    s = load_session(tmp_path, check_images=False)  # and the lazy loader checks it too
    with pytest.raises(SessionError, match="320×240"):
        s.views[1].load_left()


def test_sixteen_bit_png_rejected(tmp_path):
    make_session(tmp_path)
    path = tmp_path / "right/v000.png"
    cv2.imwrite(str(path), np.zeros((H, W, 3), np.uint16))
    _expect(tmp_path, [str(path), "view 'v000'", "key 'right'", "16-bit"])


@pytest.mark.parametrize("ext", ["png", "jpg"])
def test_grey_image_rejected(tmp_path, ext):
    # decoded as colour it would pass, and the colour detector would find nothing in it
    make_session(tmp_path, ext=ext)
    path = tmp_path / f"left/v002.{ext}"
    cv2.imwrite(str(path), np.full((H, W), 128, np.uint8))
    _expect(tmp_path, [str(path), "view 'v002'", "key 'left'", "grey (1-channel)", "colour"])


def test_left_and_right_the_same_file_rejected(tmp_path):
    make_session(tmp_path)
    _edit(tmp_path, lambda m: m["views"][1].update(right=m["views"][1]["left"]))
    _expect(tmp_path, ["view 'v001'", "keys 'left' and 'right' name the same file"])


@pytest.mark.parametrize("q", [[1.0, 0.0, 0.0, 0.1], [0.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]])
def test_non_unit_quaternion(tmp_path, q):
    make_session(tmp_path)
    _edit(tmp_path, lambda m: m["views"][1]["pose"].__setitem__("q", q))
    _expect(tmp_path, [str(tmp_path / "session.yaml"), "view 'v001'", "key 'pose.q'", "not unit length"])


def test_nearly_unit_quaternion_accepted(tmp_path):
    """Hand-typed quaternions with 4 decimals are accepted and renormalised."""
    make_session(tmp_path)
    _edit(tmp_path, lambda m: m["views"][0]["pose"].__setitem__("q", [0.7071, 0.0, 0.0, 0.7071]))
    R = load_session(tmp_path).views[0].world_T_left[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("key,index,value", [("t", 2, float("nan")), ("q", 0, float("nan")),
                                             ("t", 0, float("inf")), ("t", 1, "abc")])
def test_nan_in_pose(tmp_path, key, index, value):
    make_session(tmp_path)
    _edit(tmp_path, lambda m: m["views"][2]["pose"][key].__setitem__(index, value))
    _expect(tmp_path, [str(tmp_path / "session.yaml"), "view 'v002'", f"key 'pose.{key}'"])


def test_nan_written_by_hand(tmp_path):
    """YAML's own spelling of NaN (.nan) is caught as well."""
    make_session(tmp_path)
    path = tmp_path / "session.yaml"
    text = path.read_text()
    assert "t: [0.1, -1.0, 0.5]" in text  # poses are written in flow style, as in the spec
    path.write_text(text.replace("t: [0.1, -1.0, 0.5]", "t: [.nan, -1.0, 0.5]"))
    _expect(tmp_path, ["view 'v001'", "key 'pose.t'", "NaN"])


def test_pose_wrong_length_and_missing(tmp_path):
    make_session(tmp_path)
    _edit(tmp_path, lambda m: m["views"][0]["pose"].__setitem__("t", [0.0, 1.0]))
    _expect(tmp_path, ["view 'v000'", "key 'pose.t'", "list of 3"])
    _edit(tmp_path, lambda m: m["views"][0].pop("pose"))
    _expect(tmp_path, ["view 'v000'", "key 'pose' is missing"])


def test_duplicate_view_id(tmp_path):
    make_session(tmp_path)
    _edit(tmp_path, lambda m: m["views"][2].__setitem__("id", "v000"))
    _expect(tmp_path, [str(tmp_path / "session.yaml"), "view 'v000'", "key 'id'", "duplicate"])


@pytest.mark.parametrize("fmt", ["citrus-session/2", None, 1])
def test_unknown_format_version(tmp_path, fmt):
    make_session(tmp_path)
    _edit(tmp_path, lambda m: m.__setitem__("format", fmt))
    _expect(tmp_path, [str(tmp_path / "session.yaml"), "key 'format'", "unknown format version", FORMAT])


@pytest.mark.parametrize("sigma,key", [({"t": -0.001, "r": 0.001}, "pose_sigma.t"),
                                       ({"t": 0.001, "r": "big"}, "pose_sigma.r"),
                                       ({"t": 0.001, "r": float("nan")}, "pose_sigma.r"),
                                       ({"t": 0.001}, "pose_sigma"), (0.002, "pose_sigma")])
def test_bad_pose_sigma(tmp_path, sigma, key):
    make_session(tmp_path)
    _edit(tmp_path, lambda m: m["views"][1].__setitem__("pose_sigma", sigma))
    _expect(tmp_path, [str(tmp_path / "session.yaml"), "view 'v001'", f"key '{key}'"])


def test_other_bad_inputs(tmp_path):
    make_session(tmp_path)
    _edit(tmp_path, lambda m: m["views"][1].__setitem__("stamp", "noon"))
    _expect(tmp_path, ["view 'v001'", "key 'stamp'"])
    _edit(tmp_path, lambda m: m["views"][1].__setitem__("stamp", 1.0) or m["views"][0].pop("id"))
    _expect(tmp_path, ["views[0]", "key 'id' is missing"])
    _edit(tmp_path, lambda m: m.__setitem__("views", []))
    _expect(tmp_path, ["key 'views'"])
    (tmp_path / "session.yaml").write_text("format: [unclosed\n")
    _expect(tmp_path, ["session.yaml", "not valid YAML"])



def test_misspelt_keys_are_named(tmp_path):
    """A misspelt optional key would be ignored silently (version 1 readers skip keys they do not
    know): a misspelt pose_sigma would make a view's pose exact. The reader warns, naming the file,
    the views and the key meant; a misspelt required key is named in its error."""
    make_session(tmp_path)
    assert load_session(tmp_path).warnings == ()
    _edit(tmp_path, lambda m: m["views"][1].__setitem__("pose_sigmx", m["views"][1].pop("pose_sigma")))
    s = load_session(tmp_path)
    assert s.views[1].pose_sigma is None  # the format says so: the key is ignored
    (warning,) = s.warnings
    for part in (str(tmp_path / "session.yaml"), "v001", "'pose_sigmx'", "did you mean 'pose_sigma'", "exact"):
        assert part in warning, f"{part!r} not in {warning!r}"
    _edit(tmp_path, lambda m: m["views"][1].pop("pose_sigmx") and m["views"][2].__setitem__("exposure", 0.01))
    assert load_session(tmp_path).warnings == ()  # an extension key is not a misspelling
    _edit(tmp_path, lambda m: m["views"][0].__setitem__("Pose", m["views"][0].pop("pose")))
    _expect(tmp_path, ["view 'v000'", "key 'pose' is missing", "found 'Pose'"])
    _edit(tmp_path, lambda m: m["views"][0].__setitem__("pose", m["views"][0].pop("Pose"))
          or m.__setitem__("view", m.pop("views")))
    _expect(tmp_path, ["key 'views'", "found 'view'"])


def test_cli_prints_the_session_warnings(tmp_path, capsys):
    from pipeline.cli import main

    make_session(tmp_path / "S")
    _edit(tmp_path / "S", lambda m: m["views"][1].__setitem__("pose_sigmx", m["views"][1].pop("pose_sigma")))
    main(["detect", str(tmp_path / "S"), "--out", str(tmp_path / "D"), "--method", "statistical"])
    err = capsys.readouterr().err
    assert "citrusmap detect: warning:" in err and "did you mean 'pose_sigma'" in err


def test_fruit_key_round_trip_and_errors(tmp_path):
    from pipeline.session import FruitPrior

    make_session(tmp_path)
    assert load_session(tmp_path).fruit is None
    _edit(tmp_path, lambda m: m.__setitem__("fruit", {"semi_axes": [0.03, 0.03, 0.027], "size_sigma": 0.002}))
    assert load_session(tmp_path).fruit == FruitPrior((0.03, 0.03, 0.027), 0.002)
    _edit(tmp_path, lambda m: m["fruit"].pop("size_sigma"))
    assert load_session(tmp_path).fruit == FruitPrior((0.03, 0.03, 0.027), None)
    for bad, parts in (({"semi_axes": [44.5, 44.5, 37.5]}, ["key 'fruit.semi_axes'", "millimetres?"]),
                       ({"semi_axes": [0.03, 0.027]}, ["key 'fruit.semi_axes'", "list of 3"]),
                       ({"semi_axes": [0.03, -0.03, 0.027]}, ["key 'fruit.semi_axes'", "outside"]),
                       ({"semi_axes": [0.03, 0.03, 0.027], "size_sigma": 0.05}, ["key 'fruit.size_sigma'"]),
                       ({"size_sigma": 0.001}, ["key 'fruit'", "semi_axes"]), (0.03, ["key 'fruit'"])):
        _edit(tmp_path, lambda m: m.__setitem__("fruit", bad))
        _expect(tmp_path, [str(tmp_path / "session.yaml")] + parts)
    _edit(tmp_path, lambda m: m.pop("fruit") and m.__setitem__("Fruit", {"semi_axes": [0.03, 0.03, 0.027]}))
    assert "did you mean 'fruit'" in load_session(tmp_path).warnings[0]


def test_working_distance_key_round_trip_and_errors(tmp_path):
    from pipeline.session import write_session

    make_session(tmp_path)
    assert load_session(tmp_path).working_distance is None
    _edit(tmp_path, lambda m: m.__setitem__("working_distance", [0.4, 2.2]))
    session = load_session(tmp_path)
    assert session.working_distance == (0.4, 2.2) and session.warnings == ()
    write_session(tmp_path / "copy", session.rig, [], working_distance=(0.4, 2.2))
    assert yaml.safe_load((tmp_path / "copy" / "session.yaml").read_text())["working_distance"] == [0.4, 2.2]
    for bad, parts in (([300, 1500], ["millimetres?"]), ([1.5, 0.3], ["near < far"]), ([0.01, 1.0], ["near < far"]),
                       (1.5, ["needs [near, far]"]), ([0.3, 1.0, 2.0], ["needs [near, far]"]),
                       ([0.3, "far"], ["not a number"])):
        _edit(tmp_path, lambda m: m.__setitem__("working_distance", bad))
        _expect(tmp_path, [str(tmp_path / "session.yaml"), "key 'working_distance'"] + parts)
    _edit(tmp_path, lambda m: m.pop("working_distance") and m.__setitem__("working_distances", [0.3, 1.5]))
    assert "did you mean 'working_distance'" in load_session(tmp_path).warnings[0]

def test_right_image_with_mono_calibration(tmp_path):
    make_session(tmp_path, mono=True)
    cv2.imwrite(str(tmp_path / "right/v000.png"), _image(0))
    _edit(tmp_path, lambda m: m["views"][0].__setitem__("right", "right/v000.png"))
    _expect(tmp_path, ["view 'v000'", "key 'right'", "no right camera"])


def test_bad_ground_truth(tmp_path):
    make_session(tmp_path)
    (tmp_path / "ground_truth.csv").write_text("id,x,y\nf0,1,2\n")
    with pytest.raises(SessionError, match="lacks column"):
        read_ground_truth(tmp_path / "ground_truth.csv")
    (tmp_path / "ground_truth.csv").write_text("id,x,y,z\nf0,1,2,zz\n")
    with pytest.raises(SessionError, match="fruit 'f0'"):
        read_ground_truth(tmp_path / "ground_truth.csv")
