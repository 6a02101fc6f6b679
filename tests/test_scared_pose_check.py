"""The camera-pose reading check: it names the reading a SCARED-layout folder was written with."""

import json

import numpy as np
import pytest

from selfsup_depth.data.scared_pose_check import check_scared_pose_reading, pose_reading_errors, read_scene_points
from selfsup_depth.data.synthetic_scared import write_scared


@pytest.fixture(scope="module")
def scared_root(tmp_path_factory):
    return write_scared(tmp_path_factory.mktemp("pose") / "scared", 1, 12, (48, 64), seed=3)


def _invert_stored_poses(root):
    for path in (root / "dataset1/keyframe1/image_02/data/frame_data").glob("*.json"):
        record = json.loads(path.read_text())
        record["camera-pose"] = np.linalg.inv(np.array(record["camera-pose"])).tolist()
        path.write_text(json.dumps(record))


@pytest.mark.parametrize("frames", [(0, 1), (2, 11)])
def test_the_writer_s_reading_is_found(scared_root, frames):
    errors = check_scared_pose_reading(scared_root, "dataset1/keyframe1", *frames)
    assert errors["best"] == "as_stored"
    # The right reading is far closer than the wrong one, and closer than not moving at all (a tube
    # moved along itself stays near its own wall, so the identity is a weak baseline).
    assert errors["as_stored"] < 0.3 * errors["inverted"]
    assert errors["as_stored"] < errors["identity"]


def test_inverted_poses_are_found(scared_root, tmp_path):
    root = write_scared(tmp_path / "inverted", 1, 12, (48, 64), seed=3)
    _invert_stored_poses(root)
    errors = check_scared_pose_reading(root, "dataset1/keyframe1", 2, 11)
    assert errors["best"] == "inverted"
    assert errors["inverted"] == pytest.approx(
        check_scared_pose_reading(scared_root, "dataset1/keyframe1", 2, 11)["as_stored"], rel=1e-6
    )


def test_read_scene_points_is_in_file_order_and_drops_unknown(scared_root):
    points = read_scene_points(scared_root / "dataset1/keyframe1/image_02/data/groundtruth/scene_points000000.tiff")
    assert points.shape[1] == 3 and (points[:, 2] > 0).all()
    assert len(points) <= 48 * 64  # the bottom half (the absent right view) is all zeros and dropped


def test_bad_input(scared_root, tmp_path):
    cloud = np.ones((5, 3))
    with pytest.raises(ValueError, match="pose_a"):
        pose_reading_errors(cloud, cloud, np.eye(3), np.eye(4))
    with pytest.raises(ValueError, match="points_b"):
        pose_reading_errors(cloud, np.ones((5, 2)), np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="layout"):
        check_scared_pose_reading(scared_root, "dataset1/keyframe1", 0, 1, layout="kitti")
    with pytest.raises(FileNotFoundError, match="scene_points000099"):
        check_scared_pose_reading(scared_root, "dataset1/keyframe1", 0, 99)
