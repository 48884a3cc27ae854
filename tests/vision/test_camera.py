import numpy as np
import pytest

from services.vision import se3
from services.vision.camera import PinholeCamera, StereoRig
from shared.errors import ValidationFailed

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def rig() -> StereoRig:
    T = se3.look_at(np.array([0.0, -0.1, 1.0]), np.zeros(3), up=np.array([0, 1.0, 0]))
    left = PinholeCamera("left", K, 640, 480, T)
    return StereoRig(left, left.moved(T @ se3.make_T(np.eye(3), [0.1, 0, 0])))


def test_project_backproject_roundtrip():
    cam = rig().left
    rng = np.random.default_rng(0)
    P = rng.uniform(-0.2, 0.2, size=(50, 3))
    uv = cam.project(P)
    Pc = P @ cam.camera_T_world[:3, :3].T + cam.camera_T_world[:3, 3]
    back = cam.backproject(uv, Pc[:, 2])
    assert np.allclose(back, P, atol=1e-9)
    on_plane = cam.intersect_plane(uv, np.array([0, 0, 0.0]), np.array([0, 0, 1.0]))
    assert np.allclose(on_plane[:, 2], 0, atol=1e-9)


def test_triangulation_is_exact_on_noise_free_matches():
    r = rig()
    P = np.random.default_rng(1).uniform(-0.2, 0.2, size=(40, 3))
    X = r.triangulate(r.left.project(P), r.right.project(P))
    Xw = X @ r.left.world_T_camera[:3, :3].T + r.left.world_T_camera[:3, 3]
    assert np.abs(Xw - P).max() < 1e-6
    assert r.epipolar_distance(r.left.project(P), r.right.project(P)).max() < 1e-6
    # a wrong correspondence violates the epipolar constraint
    assert r.epipolar_distance(r.left.project(P[:1]), r.right.project(P[:1]) + [0, 5.0])[0] > 4.0


def test_rectification_aligns_rows():
    r = rig()
    P = np.random.default_rng(2).uniform(-0.15, 0.15, size=(20, 3))
    rect = r.rectification()
    pl = __import__("cv2").undistortPoints(r.left.project(P).reshape(-1, 1, 2), K, None, R=rect.R1, P=rect.P1).reshape(-1, 2)
    pr = __import__("cv2").undistortPoints(r.right.project(P).reshape(-1, 1, 2), K, None, R=rect.R2, P=rect.P2).reshape(-1, 2)
    assert np.abs(pl[:, 1] - pr[:, 1]).max() < 1e-6
    img = np.zeros((480, 640, 3), np.uint8)
    a, b = rect.rectify(img, img)
    assert a.shape == img.shape and b.shape == img.shape


def test_bad_camera_inputs_are_rejected():
    with pytest.raises(ValidationFailed, match="3x3 intrinsics"):
        PinholeCamera("x", np.eye(2), 640, 480)
    with pytest.raises(ValidationFailed, match="orthonormal"):
        PinholeCamera("x", K, 640, 480, np.diag([2.0, 1, 1, 1]))
    left = rig().left
    with pytest.raises(ValidationFailed, match="baseline"):
        StereoRig(left, left)
