import json
import math

import cv2
import numpy as np
import pytest
import torch

from egopose_pl import camera as C

from helpers.ocam_calibrations import MPI, UNREALEGO, ocam

CAMERAS = {
    "kannala_brandt": C.XR_EGOPOSE_RAW,
    "kb_crop368": C.xr_egopose_camera(800, 368),
    "equidistant": C.synthetic_equidistant_camera(1024, 190),
    "pinhole_h36m": C.Pinhole(fx=1145.0, fy=1144.0, cx=512.5, cy=515.4, width=1000, height=1002,
                              k=(-0.207, 0.247, -0.003), p=(-0.0009, -0.0001)),
    "ocam_mpi": ocam(MPI),
    "ocam_unrealego": ocam(UNREALEGO),
    "ocam_mpi_256": ocam(MPI).crop(128, 0, 1024, 1024).resize(256, 256),  # the MPI image pipeline
}
OCAM_FOV_DEG = {"ocam_mpi": 100, "ocam_unrealego": 90}  # MPI: 95 deg at the 512 px circle; UnrealEgo: ~82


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


@pytest.mark.parametrize("name", ["kb_crop368", "equidistant", "ocam_mpi_256", "ocam_unrealego"])
def test_rotation_about_principal_point_equals_rotating_3d(name):
    cam = CAMERAS[name]
    pts = rays(85)
    # augmentation range; fx != fy by 0.03% adds 0.06 px at 90 deg; MPI's affine (c = 0.99975) 0.08 px on the
    # raw 1280 x 1024 frame, 0.02 on its 256 px crop
    for deg in (-40.0, 12.5, 30.0):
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
    d = CAMERAS["ocam_mpi"].to_dict()
    for name, value in (("w2c", []), ("c2w", [1.0, "x"]), ("affine", [1.0, 0.0])):
        with pytest.raises(ValueError, match=f"bad camera parameters: {name}"):
            C.camera_from_dict({**d, "params": {**d["params"], name: value}})
    with pytest.raises(ValueError, match="c2w"):  # a polynomial too short
        C.camera_from_dict({**d, "params": {**d["params"], "c2w": [-292.0]}})


def test_xr_egopose_world_to_camera():
    # Camera at (0, 170, 10) cm with no rotation looks along world -Z with y up: OpenCV flips y and z.
    M = C.xr_egopose_world_to_camera([0, 170, 10], [0, 0, 0])
    p = C.transform_points(M, np.array([[0.0, 160.0, -20.0]]))
    assert np.allclose(p, [[0.0, 10.0, 30.0]])
    # a rotation about the world x axis by -90 degrees looks straight down
    M = C.xr_egopose_world_to_camera([0, 170, 0], [-90, 0, 0])
    feet = C.transform_points(M, np.array([[0.0, 0.0, 0.0]]))
    assert np.allclose(feet, [[0, 0, 170]], atol=1e-9)


# -- ocam (Scaramuzza / OCamCalib) -------------------------------------------------------------------------
def _angle(a, b):
    """Angles (radians) between (..., 3) directions."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1))


@pytest.mark.parametrize("name", list(OCAM_FOV_DEG))
def test_ocam_round_trip_over_the_field_of_view(name):
    cam = CAMERAS[name]
    pts = np.concatenate([rays(OCAM_FOV_DEG[name], 2000), [[0.0, 0.0, 1.0]]])  # the axis too
    r, valid = cam.unproject(cam.project(pts))
    assert valid.all() and _angle(r, pts).max() < 1e-4
    # and from pixels: every pixel inside the image circle comes back to itself
    rng = np.random.default_rng(1)
    rad, phi = 512 * np.sqrt(rng.uniform(0, 1, 2000)), rng.uniform(-math.pi, math.pi, 2000)
    uv = np.stack([cam.cx + rad * np.cos(phi), cam.cy + rad * np.sin(phi)], -1)
    r, valid = cam.unproject(uv)
    assert valid.all() and np.abs(cam.project(r) - uv).max() < 0.05


def test_ocam_matches_hand_computed_points():
    """The published formula, evaluated here term by term from the MPI calibration's numbers."""
    cam = CAMERAS["ocam_mpi"]
    c, d, e = MPI["affine"]
    cx, cy = MPI["intrinsic"][0][2], MPI["intrinsic"][1][2]
    for x, y, z in ((0.3, -0.2, 1.0), (-0.5, 0.4, 0.1), (0.7, 0.1, -0.25)):  # ~20, ~81 and ~109 deg off-axis
        r = math.sqrt(x * x + y * y)
        theta = math.atan(-z / r)
        rho = sum(a * theta**i for i, a in enumerate(MPI["polynomialW2C"]))
        xs, ys = x * rho / r, y * rho / r
        u, v = cx + c * xs + d * ys, cy + e * xs + ys
        assert np.allclose(cam.project(np.array([x, y, z])), (u, v), atol=1e-9)
        # unprojection of that pixel by the C2W formula
        det = c - d * e
        xs2, ys2 = ((u - cx) - d * (v - cy)) / det, (-e * (u - cx) + c * (v - cy)) / det
        rho2 = math.hypot(xs2, ys2)
        zoc = sum(a * rho2**i for i, a in enumerate(MPI["polynomialC2W"]))
        ray = np.array([xs2, ys2, -zoc]) / math.sqrt(xs2**2 + ys2**2 + zoc**2)
        got, valid = cam.unproject(np.array([u, v]))
        assert valid and np.allclose(got, ray, atol=1e-12)
        assert _angle(ray, np.array([x, y, z])) < 1e-4
    assert np.allclose(cam.project(np.array([0.0, 0.0, 2.0])), (cx, cy))  # r = 0: the principal point
    assert np.isnan(cam.project(np.array([0.0, 0.0, -2.0]))).all()      # straight behind: nothing
    # 90 deg off-axis: theta = 0, rho = W2C[0] = 478.6 px (the reference's number)
    assert abs(cam.project(np.array([1.0, 0.0, 0.0]))[0] - cx - c * MPI["polynomialW2C"][0]) < 1e-9


def test_ocam_torch_equals_numpy():
    cam = CAMERAS["ocam_mpi"].crop(128, 0, 1024, 1024).resize(256, 256)
    pts = np.concatenate([rays(100), [[0.0, 0.0, 1.0]]])
    out = cam.project(torch.tensor(pts))
    assert isinstance(out, torch.Tensor) and np.allclose(out.numpy(), cam.project(pts), atol=1e-9)
    r, valid = cam.unproject(out)
    r_np, valid_np = cam.unproject(out.numpy())
    assert isinstance(r, torch.Tensor) and np.allclose(r.numpy(), r_np, atol=1e-12) and valid.all() and valid_np.all()
    p = torch.tensor(pts[:5], requires_grad=True)
    cam.project(p).sum().backward()
    assert torch.isfinite(p.grad).all()


@pytest.mark.parametrize("calib,centre", [(MPI, (614.93216999, 527.53465649)),
                                          (UNREALEGO, (511.1183388444314, 510.8730105600536))],
                         ids=["mpi_intrinsic", "unrealego_image_center"])
def test_ocam_from_json_key_sets(tmp_path, calib, centre):
    path = tmp_path / "calib.json"
    path.write_text(json.dumps(calib))
    cam = C.ocam_from_json(path)
    assert (cam.cx, cam.cy) == centre and (cam.width, cam.height) == tuple(calib["size"])
    assert cam.c2w == tuple(calib["polynomialC2W"]) and cam.w2c == tuple(calib["polynomialW2C"])
    assert cam.affine == tuple(calib["affine"]) and cam.fx == cam.fy == -calib["polynomialC2W"][0]
    assert cam == ocam(calib)
    back = C.camera_from_dict(json.loads(json.dumps(cam.to_dict())))  # the Sample schema's camera field
    assert back == cam
    from egopose_pl.inference.infer import load_camera

    assert load_camera(str(path))[0] == cam  # `egopose infer --camera calib.json`


def test_ocam_affine_terms_are_honoured():
    plain = ocam({**MPI, "affine": [1.0, 0.0, 0.0]})
    cam = CAMERAS["ocam_mpi"]
    p = np.array([0.6, 0.5, 0.2])
    du, dv = plain.project(p) - (plain.cx, plain.cy)
    c, d, e = MPI["affine"]
    assert np.allclose(cam.project(p) - (cam.cx, cam.cy), (c * du + d * dv, e * du + dv), atol=1e-9)
    assert np.abs(cam.project(p) - plain.project(p)).max() > 0.05  # the terms do move the point


def test_ocam_bad_calibration_names_file_and_key(tmp_path):
    path = tmp_path / "bad.json"
    for broken, key in (({k: v for k, v in MPI.items() if k != "polynomialW2C"}, "polynomialW2C"),
                        ({k: v for k, v in MPI.items() if k != "intrinsic"}, "image_center"),
                        ({**MPI, "affine": [1.0, 0.0]}, "affine"),
                        ({**UNREALEGO, "image_center": [1.0, "x"]}, "image_center"),
                        ({**MPI, "polynomialC2W": [292.4, 0.0, 1e-3]}, "polynomialC2W"),
                        ({**MPI, "size": [1280.5, 1024]}, "size")):
        path.write_text(json.dumps(broken))
        with pytest.raises(ValueError, match=rf"bad\.json.*'{key}'"):
            C.ocam_from_json(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match=r"bad\.json"):
        C.ocam_from_json(path)


def test_ocam_rotation_refused_for_anisotropic_affine():
    with pytest.raises(ValueError, match="isotropic"):
        ocam({**MPI, "affine": [1.05, 0.0, 0.0]}).rotate(0.1)


def test_ocam_pixel_density_follows_the_polynomial():
    """Radial density = (d rho / d theta) / distance, tangential = (rho / sin angle) / distance (affine = I)."""
    cam = ocam({**MPI, "affine": [1.0, 0.0, 0.0]})
    w2c = MPI["polynomialW2C"]
    for deg, dist in ((20.0, 0.5), (70.0, 1.2), (100.0, 0.8)):
        a = math.radians(deg)
        p = dist * np.array([math.sin(a), 0.0, math.cos(a)])
        theta = a - math.pi / 2
        rho = sum(k * theta**i for i, k in enumerate(w2c))
        drho = sum(i * k * theta ** (i - 1) for i, k in enumerate(w2c) if i)
        radial, tangential = C.pixel_density(cam, p)
        assert radial == pytest.approx(drho / (dist * 100), rel=1e-5)
        assert tangential == pytest.approx(rho / math.sin(a) / (dist * 100), rel=1e-5)


def test_rigid_fit_recovers_a_rigid_transform_and_never_reflects():
    from egopose_pl.camera import euler_sxyz, rigid_fit, transform_points

    rng = np.random.default_rng(3)
    points = rng.normal(0, 0.5, (17, 3))
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = euler_sxyz(0.4, -1.2, 2.0), [0.06, -0.01, 0.2]
    np.testing.assert_allclose(rigid_fit(points, transform_points(m, points)), m, atol=1e-12)
    mirrored = points * [-1, 1, 1]  # no rotation maps a point set onto its mirror image: the fit stays a rotation
    fit = rigid_fit(points, mirrored)
    assert np.linalg.det(fit[:3, :3]) == pytest.approx(1.0)
    assert np.abs(transform_points(fit, points) - mirrored).max() > 0.1
