import math

import cv2
import numpy as np
import pytest
import torch

from egopose_pl import camera as C

CAMERAS = {
    "kannala_brandt": C.XR_EGOPOSE_RAW,
    "kb_crop368": C.xr_egopose_camera(800, 368),
    "equidistant": C.synthetic_equidistant_camera(1024, 190),
    "pinhole_h36m": C.Pinhole(fx=1145.0, fy=1144.0, cx=512.5, cy=515.4, width=1000, height=1002,
                              k=(-0.207, 0.247, -0.003), p=(-0.0009, -0.0001)),
}


def rays(max_deg, n=500, seed=0):
    rng = np.random.default_rng(seed)
    theta = np.radians(rng.uniform(0, max_deg, n))
    phi = rng.uniform(-math.pi, math.pi, n)
    d = rng.uniform(0.2, 3.0, n)[:, None]
    return d * np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)


def test_xr_egopose_radii_match_reference():
    cam = C.XR_EGOPOSE_RAW
    for deg, r in ((30, 182), (60, 345), (90, 459), (95, 470)):
        t = math.radians(deg)
        u = cam.project(np.array([math.sin(t), 0.0, math.cos(t)]))[0] - cam.cx
        assert abs(u - r) < 1.0


@pytest.mark.parametrize("name,max_deg", [("kannala_brandt", 100), ("kb_crop368", 100), ("equidistant", 95),
                                          ("pinhole_h36m", 30)])
def test_project_unproject_round_trip(name, max_deg):
    cam = CAMERAS[name]
    pts = rays(max_deg)
    uv = cam.project(pts)
    r, valid = cam.unproject(uv)
    assert valid.all()
    assert np.allclose(r, pts / np.linalg.norm(pts, axis=-1, keepdims=True), atol=1e-6)


def test_fisheye_projects_beyond_90_degrees_without_mirroring():
    cam = C.synthetic_equidistant_camera(1024, 190)
    behind = np.array([[1.0, 0.0, -0.2], [-1.0, 0.0, -0.2]])  # ~101 degrees off-axis
    uv = cam.project(behind)
    assert uv[0, 0] > cam.cx + cam.fx * math.radians(90) and uv[1, 0] < cam.cx - cam.fx * math.radians(90)
    # cv2.fisheye would use atan(r/z) and put it on the wrong side; we use atan2
    theta = math.atan2(1.0, -0.2)
    assert uv[0, 0] - cam.cx == pytest.approx(cam.fx * theta)


def test_unproject_flags_points_beyond_the_turning_point():
    cam = C.XR_EGOPOSE_RAW
    far = np.array([[cam.cx + 2000.0, cam.cy]])
    _, valid = cam.unproject(far)
    assert not valid[0]


def test_matches_opencv_fisheye_inside_90_degrees():
    cam = C.XR_EGOPOSE_RAW
    pts = rays(80)
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])
    ref, _ = cv2.fisheye.projectPoints(pts[None].astype(np.float64), np.zeros(3), np.zeros(3), K, np.array(cam.k))
    assert np.allclose(cam.project(pts), ref[0], atol=1e-6)


def test_torch_project_equals_numpy():
    cam = C.xr_egopose_camera()
    pts = rays(100)
    out = cam.project(torch.tensor(pts))
    assert isinstance(out, torch.Tensor) and np.allclose(out.numpy(), cam.project(pts), atol=1e-9)
    pin = CAMERAS["pinhole_h36m"]
    assert np.allclose(pin.project(torch.tensor(rays(30))).numpy(), pin.project(rays(30)), atol=1e-9)


def test_pinhole_matches_h36m_formula_and_rejects_points_behind():
    cam = CAMERAS["pinhole_h36m"]
    X = np.array([0.3, -0.2, 4.0])
    x, y = X[0] / X[2], X[1] / X[2]
    r2 = x * x + y * y
    k, p = cam.k, cam.p
    radial = 1 + k[0] * r2 + k[1] * r2**2 + k[2] * r2**3
    tan = p[1] * x + p[0] * y
    u = cam.fx * (x * (radial + tan) + p[1] * r2) + cam.cx
    v = cam.fy * (y * (radial + tan) + p[0] * r2) + cam.cy
    assert np.allclose(cam.project(X), (u, v))
    assert np.isnan(cam.project(np.array([0.0, 0.0, -1.0]))).all()


@pytest.mark.parametrize("name", ["kb_crop368", "equidistant"])
def test_rotation_about_principal_point_equals_rotating_3d(name):
    cam = CAMERAS[name]
    pts = rays(85)
    for deg in (-40.0, 12.5, 30.0):  # augmentation range; fx != fy by 0.03% adds 0.06 px at 90 deg
        alpha = math.radians(deg)
        new_cam, R = cam.rotate(alpha)
        A = cam.rotate_affine(alpha)
        uv = cam.project(pts)
        uv_rot = uv @ A[:, :2].T + A[:, 2]
        err = np.abs(new_cam.project(pts @ R.T) - uv_rot).max()
        assert err < 0.05, (deg, err)
    # cv2 agrees on the image warp
    assert np.allclose(cam.rotate_affine(0.3), cv2.getRotationMatrix2D((cam.cx, cam.cy), math.degrees(0.3), 1.0))


def test_rotation_refused_for_asymmetric_lens():
    with pytest.raises(ValueError):
        CAMERAS["pinhole_h36m"].rotate(0.1)


@pytest.mark.parametrize("name", list(CAMERAS))
def test_flip_mirrors_x(name):
    cam = CAMERAS[name]
    pts = rays(30 if name.startswith("pinhole") else 85)
    A = cam.flip_affine()
    uv = cam.project(pts)
    flipped = cam.flip().project(pts * np.array([-1.0, 1.0, 1.0]))
    assert np.allclose(flipped, uv @ A[:, :2].T + A[:, 2], atol=1e-6)


@pytest.mark.parametrize("name", list(CAMERAS))
def test_zoom_crop_resize_move_2d_like_the_image(name):
    cam = CAMERAS[name]
    pts = rays(30 if name.startswith("pinhole") else 85)
    uv = cam.project(pts)
    z = cam.zoom(1.1)
    A = cam.zoom_affine(1.1)
    assert np.allclose(z.project(pts), uv @ A[:, :2].T + A[:, 2], atol=1e-6)
    c = cam.crop(7, 3, cam.width - 20, cam.height - 10)
    assert np.allclose(c.project(pts), uv - (7, 3), atol=1e-6)
    r = cam.resize(cam.width // 2, cam.height // 3)
    A = cam.resize_affine(cam.width // 2, cam.height // 3)
    assert np.allclose(r.project(pts), uv @ A[:, :2].T + A[:, 2], atol=1e-6)


def test_resize_follows_cv2_pixel_centres():
    img = np.zeros((100, 200), np.uint8)
    img[40, 120] = 255
    cam = C.Equidistant(fx=50, fy=50, cx=120, cy=40, width=200, height=100)
    small = cv2.resize(img.astype(np.float32), (50, 25), interpolation=cv2.INTER_AREA)
    y, x = np.unravel_index(np.argmax(small), small.shape)
    r = cam.resize(50, 25)
    assert abs(r.cx - x) <= 0.5 and abs(r.cy - y) <= 0.5


def test_xr_egopose_crop_is_centred_on_principal_point():
    assert C.centered_crop_box(C.XR_EGOPOSE_RAW, 800) == (255, 0)
    cam = C.xr_egopose_camera(800, 368)
    assert cam.width == cam.height == 368
    assert abs(cam.cx - 183.5) < 0.2 and abs(cam.cy - 183.5) < 1.0


@pytest.mark.parametrize("name", list(CAMERAS))
def test_dict_round_trip(name):
    cam = CAMERAS[name]
    back = C.camera_from_dict(cam.to_dict())
    assert back == cam and type(back) is type(cam)


def test_bad_camera_dict_is_named():
    with pytest.raises(ValueError, match="model"):
        C.camera_from_dict({"params": {}, "width": 1, "height": 1})
    with pytest.raises(ValueError, match="bad camera parameters"):
        C.camera_from_dict({"model": "pinhole", "params": {"fx": 1.0}, "width": 1, "height": 1})


def test_xr_egopose_world_to_camera():
    # Camera at (0, 170, 10) cm with no rotation looks along world -Z with y up: OpenCV flips y and z.
    M = C.xr_egopose_world_to_camera([0, 170, 10], [0, 0, 0])
    p = C.transform_points(M, np.array([[0.0, 160.0, -20.0]]))
    assert np.allclose(p, [[0.0, 10.0, 30.0]])
    # a rotation about the world x axis by -90 degrees looks straight down
    M = C.xr_egopose_world_to_camera([0, 170, 0], [-90, 0, 0])
    feet = C.transform_points(M, np.array([[0.0, 0.0, 0.0]]))
    assert np.allclose(feet, [[0, 0, 170]], atol=1e-9)
