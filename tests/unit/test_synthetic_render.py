"""Renderer and rig: labels under joints, occlusion vs depth order, left is where the lens puts it."""

from __future__ import annotations

import numpy as np
import pytest

from egopose_pl.camera import pixel_density
from egopose_pl.data.synthetic.body import DOFS, forward_kinematics, procedural_motion, random_body
from egopose_pl.data.synthetic.render import (
    JOINT_PARTS,
    OCCLUSION_SPHERES,
    PART_NAMES,
    PARTS,
    Appearance,
    Renderer,
    _anchor,
    _radii,
    joint_visibility,
    part_spheres,
    random_appearance,
    random_room,
)
from egopose_pl.data.synthetic.rig import camera_poses, density_table, lens_camera, random_mount, world_to_camera
from egopose_pl.skeleton import HEATMAP_JOINTS, HEATMAP_TO_POSE, LOWER_BODY, UPPER_BODY

SIZE = 368


@pytest.fixture(scope="module")
def scene():
    """Rendered frames of several families: per frame the label image, visibility and geometry."""
    rng = np.random.default_rng(7)
    camera = lens_camera("xr_egopose", SIZE)
    renderer = Renderer(camera)
    frames = []
    for family in ("walking", "boxing", "crouching", "reaching", "patting", "upper_stretching"):
        body = random_body(rng)
        m = procedural_motion(body, family, 40, rng)
        C, R = camera_poses(m.joints[:, 1], m.head_frames(), random_mount(rng))
        kp = world_to_camera(m.joints, C, R)[:, HEATMAP_TO_POSE]
        uv = camera.project(kp)
        dense, drad, down = part_spheres(m.joints, body, OCCLUSION_SPHERES)
        vis = joint_visibility(kp, world_to_camera(dense, C, R), drad, down, camera, uv)
        sph, rad, own = part_spheres(m.joints, body)
        sph = world_to_camera(sph, C, R)
        room = random_room(rng, m.joints[:, 0, [0, 2]].mean(0), 3.0)
        app = random_appearance(rng, (SIZE, SIZE))
        for t in range(0, 40, 8):
            image, label = renderer.render(room, C[t], R[t], sph[t], rad, own, app)
            frames.append(dict(image=image, label=label, uv=uv[t], vis=vis[t], kp=kp[t], body=body,
                               joints=m.joints[t], C=C[t], R=R[t]))
    return camera, renderer, frames


def test_image_basics(scene):
    camera, renderer, frames = scene
    img = frames[0]["image"]
    assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8
    assert (img[~renderer.valid] == 0).all() and img[renderer.valid].mean() > 20  # black outside the circle
    assert not renderer.valid[0, 0] and renderer.valid[SIZE // 2, SIZE // 2]


def test_pixel_under_visible_joint_belongs_to_its_part(scene):
    _, _, frames = scene
    hits = total = 0
    for f in frames:
        for k in np.flatnonzero(f["vis"] == 2):
            x, y = np.round(f["uv"][k]).astype(int)
            part = f["label"][y, x] - 1
            total += 1
            hits += part >= 0 and JOINT_PARTS[k, part]
    assert total > 100
    assert hits / total > 0.93, f"{hits}/{total}"


def test_joint_off_the_image_is_labelled_not_visible():
    camera = lens_camera("xr_egopose", SIZE)
    kp = np.zeros((1, 15, 3))
    kp[..., 2] = 1.0  # on the axis, 1 m ahead: visible
    kp[0, 4] = [1.0, 0.0, 0.1]  # 84 deg off-axis to the side: off the image
    kp[0, 5] = [0.0, 0.0, -1.0]  # straight behind the lens: no projection
    uv = camera.project(kp)
    vis = joint_visibility(kp, np.array([[[0.0, 0.0, -5.0]]]), np.array([0.01]), np.array([0]), camera, uv)
    assert np.isfinite(uv[0, 4]).all() and not camera.in_image(uv[0, 4])
    assert vis[0, 4] == 1 and vis[0, 5] == 0 and (np.delete(vis[0], [4, 5]) == 2).all()


def _capsule_inside(points, a, b, ra, rb, samples=24):
    """(N, 3) points inside the tapered capsule a-b (radii ra-rb), by dense sampling of the axis."""
    s = np.linspace(0, 1, samples)
    centres = a + s[:, None] * (b - a)
    radii = ra + s * (rb - ra)
    d = np.linalg.norm(points[:, None] - centres[None], axis=-1)
    return (d <= radii).any(1)


def test_occlusion_flags_agree_with_depth_order(scene):
    """Independent check: march along each joint's ray; the first body surface met belongs to one of
    the joint's own parts exactly when the joint is flagged visible."""
    _, _, frames = scene
    agree = total = 0
    for f in frames[::2]:
        body = f["body"]
        caps = []
        for _name, a, b, rad, *_ in PARTS:
            pa = _anchor(a, f["joints"][None], body)[0]
            pb = _anchor(b, f["joints"][None], body)[0]
            pa, pb = world_to_camera(np.stack([pa, pb])[None], f["C"][None], f["R"][None])[0]
            caps.append((pa, pb, *_radii(rad, body)))
        for k in np.flatnonzero(f["vis"] > 0):
            x = f["kp"][k]
            steps = np.arange(0.0, np.linalg.norm(x), 0.004)[:, None] * (x / np.linalg.norm(x))
            first, part = np.inf, None
            for p, (a, b, ra, rb) in enumerate(caps):
                inside = _capsule_inside(steps, a, b, ra, rb)
                if inside.any() and np.argmax(inside) < first:
                    first, part = np.argmax(inside), p
            visible = part is None or JOINT_PARTS[k, part]
            total += 1
            agree += visible == (f["vis"][k] == 2)
    assert total > 80
    assert agree / total > 0.93, f"{agree}/{total}"


def test_left_hand_appears_where_the_camera_puts_it():
    rng = np.random.default_rng(0)
    body = random_body(rng)
    ang = {d: np.zeros(1) for d in DOFS}
    ang.update(head_pitch=np.array([25.0]), sh_flex_L=np.array([40.0]), sh_abd_L=np.array([15.0]),
               elbow_L=np.array([70.0]), sh_abd_R=np.array([10.0]))  # left forearm forward under the camera
    joints, head = forward_kinematics(body, ang, np.zeros((1, 2)))
    camera = lens_camera("xr_egopose", SIZE)
    C, R = camera_poses(joints[:, 1], head, random_mount(rng))
    sph, rad, own = part_spheres(joints, body)
    red, blue = np.array([255.0, 0, 0]), np.array([0, 0, 255.0])
    app = Appearance({"top": blue, "bottom": blue, "shoes": blue, "sleeve": blue, "leg": blue, "skin": red},
                     np.ones((SIZE, SIZE), np.float32))
    room = random_room(rng, np.zeros(2), 2.0)
    image, label = Renderer(camera).render(room, C[0], R[0], world_to_camera(sph, C, R)[0], rad, own, app)
    hand_centre = 0.5 * (_anchor("LeftHand", joints, body) + _anchor("fingersLeft", joints, body))
    u, v = camera.project(world_to_camera(hand_centre[None], C, R)[0, 0])
    assert camera.in_image(np.array([u, v]))
    assert u > camera.cx  # the wearer's left appears on the image's right (the camera looks back at them)
    x, y = int(round(u)), int(round(v))
    assert label[y, x] == PART_NAMES.index("handLeft") + 1
    r, g, b = image[y, x].astype(int)
    assert r > 120 and b < 60, image[y, x]
    # and the mirror image of that point (same row, the other side) is not the left hand
    assert label[y, int(round(2 * camera.cx - u))] != PART_NAMES.index("handLeft") + 1


def test_pixel_density_matches_the_reference_formulas():
    """radial = (dr/dtheta) / d, tangential = (r / sin theta) / d, r = f theta_d(theta)."""
    camera = lens_camera("xr_egopose", SIZE)
    p = np.array([[0.2, 0.3, 0.5], [0.1, -0.4, -0.05]])  # 40 and 97 degrees off-axis
    radial, tangential = pixel_density(camera, p)
    d = np.linalg.norm(p, axis=-1)
    theta = np.arctan2(np.hypot(p[:, 0], p[:, 1]), p[:, 2])
    k1, k2, k3, k4 = camera.k
    t2 = theta**2
    r = camera.fx * theta * (1 + k1 * t2 + k2 * t2**2 + k3 * t2**3 + k4 * t2**4)
    dr = camera.fx * (1 + 3 * k1 * t2 + 5 * k2 * t2**2 + 7 * k3 * t2**3 + 9 * k4 * t2**4)
    np.testing.assert_allclose(radial, dr / d / 100, rtol=2e-3)
    np.testing.assert_allclose(tangential, r / np.sin(theta) / d / 100, rtol=2e-3)


def test_lower_body_gets_fewer_pixels_per_cm(scene):
    camera, _, frames = scene
    rng = np.random.default_rng(11)
    poses = []
    for family in ("walking", "talking", "greeting", "lower_stretching", "gesticulating", "boxing"):
        for _ in range(2):
            body = random_body(rng)
            m = procedural_motion(body, family, 60, rng)
            C, R = camera_poses(m.joints[:, 1], m.head_frames(), random_mount(rng))
            poses.append(world_to_camera(m.joints, C, R))
    table = density_table(camera, np.concatenate(poses))
    density = {n: np.sqrt(r * t) for n, (r, t) in table.items()}
    upper = [n for n in HEATMAP_JOINTS if n in UPPER_BODY]
    lower = [n for n in HEATMAP_JOINTS if n in LOWER_BODY]
    assert np.median([density[n] for n in lower]) < 0.6 * np.median([density[n] for n in upper])
    below_hip = [n for n in lower if "UpLeg" not in n]  # knees, feet, toes
    assert max(density[n] for n in below_hip) < min(density[n] for n in upper)
    assert density["Neck"] > 5 and density["LeftFoot"] < 1.6
