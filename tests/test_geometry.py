"""Properties of enroll.geometry: rigid transforms and the one pose formula."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from enroll import geometry as g

finite = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
vec3 = arrays(np.float64, 3, elements=finite)
angle = st.floats(-4 * np.pi, 4 * np.pi, allow_nan=False)
unit = vec3.filter(lambda v: np.linalg.norm(v) > 1e-3).map(lambda v: v / np.linalg.norm(v))


@st.composite
def rigid(draw: st.DrawFn) -> np.ndarray:
    q = draw(
        arrays(np.float64, 4, elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 0.1)
    )
    return g.make_T(Rotation.from_quat(q).as_matrix(), draw(vec3))


points = arrays(np.float64, (5, 3), elements=finite)
settings.register_profile("geometry", max_examples=60, deadline=None)
settings.load_profile("geometry")


@given(rigid())
def test_inverse_is_the_matrix_inverse(T: np.ndarray) -> None:
    np.testing.assert_allclose(g.inv_T(T) @ T, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(g.inv_T(T), np.linalg.inv(T), atol=1e-9)
    assert g.is_rigid(g.inv_T(T))


@given(rigid(), rigid(), points)
def test_composition_applies_right_to_left(A: np.ndarray, B: np.ndarray, p: np.ndarray) -> None:
    np.testing.assert_allclose(
        g.transform_points(A @ B, p), g.transform_points(A, g.transform_points(B, p)), atol=1e-9
    )
    np.testing.assert_allclose(
        g.transform_points(g.inv_T(A), g.transform_points(A, p)), p, atol=1e-9
    )


@given(rigid(), points)
def test_transforms_keep_distances(T: np.ndarray, p: np.ndarray) -> None:
    q = g.transform_points(T, p)
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    np.testing.assert_allclose(np.linalg.norm(q[:, None] - q[None], axis=2), d, atol=1e-9)


@given(vec3.filter(lambda v: np.linalg.norm(v) > 1e-3), angle)
def test_rot_axis_matches_scipy(axis: np.ndarray, theta: float) -> None:
    a = axis / np.linalg.norm(axis)
    np.testing.assert_allclose(
        g.rot_axis(axis, theta), Rotation.from_rotvec(a * theta).as_matrix(), atol=1e-9
    )
    assert g.is_rigid(g.make_T(g.rot_axis(axis, theta), np.zeros(3)))


@given(angle)
def test_rot_z_is_rot_axis_about_z_and_counter_clockwise(theta: float) -> None:
    np.testing.assert_allclose(g.rot_z(theta), g.rot_axis([0, 0, 1], theta), atol=1e-12)
    # +x turns towards +y for a small positive angle.
    assert (g.rot_z(0.1) @ [1, 0, 0])[1] > 0


@given(vec3, vec3)
def test_skew_is_the_cross_product(v: np.ndarray, u: np.ndarray) -> None:
    np.testing.assert_allclose(g.skew(v) @ u, np.cross(v, u), atol=1e-9)
    np.testing.assert_allclose(g.skew(v).T, -g.skew(v))


@given(unit, st.floats(0.0, np.pi))
def test_rotation_angle_inverts_rot_axis(axis: np.ndarray, theta: float) -> None:
    assert abs(g.rotation_angle(g.rot_axis(axis, theta)) - theta) < 1e-6


@given(rigid())
def test_is_rigid_rejects_reflections_and_scaling(T: np.ndarray) -> None:
    assert g.is_rigid(T)
    M = T.copy()
    M[:3, 0] *= -1
    assert not g.is_rigid(M)
    S = T.copy()
    S[:3, :3] *= 1.01
    assert not g.is_rigid(S)
    assert not g.is_rigid(T[:3])


# ---------------------------------------------------------------- the pose formula


def test_pose_formula_on_a_case_worked_by_hand() -> None:
    """A camera 1 m above the plate looking straight down (image x along the table's x, image y
    along its -y); an object 10 cm out along the plate's x, turned with the plate by 90°."""
    T_cam_table = np.array(
        [[1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, -1.0, 1.0], [0, 0, 0, 1.0]]
    )  # table origin 1 m in front of the camera
    T_obj_plate = g.make_T(np.eye(3), [-0.1, 0.0, 0.0])  # the plate centre 10 cm along obj -x
    T = g.T_cam_obj(T_cam_table, np.pi / 2, T_obj_plate)
    # a quarter turn counter-clockwise takes plate x to table y, which the camera sees as -y;
    # plate y goes to table -x, camera -x; up stays table z, camera -z
    expected = np.array(
        [[0.0, -1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, -0.1], [0.0, 0.0, -1.0, 1.0], [0, 0, 0, 1.0]]
    )
    np.testing.assert_allclose(T, expected, atol=1e-12)
    # and in the image (f = 500 px, centre (320, 240)) the object's origin is 50 px above it
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    uvw = K @ T[:3, 3]
    np.testing.assert_allclose(uvw[:2] / uvw[2], [320.0, 190.0], atol=1e-9)


@given(rigid(), rigid(), angle, angle, st.floats(-5.0, 5.0))
def test_the_turn_between_two_views_fixes_the_axis_and_turns_by_their_difference(
    T_cam_table: np.ndarray, T_obj_plate: np.ndarray, a: float, b: float, height: float
) -> None:
    """Between two angles the object moves by a rotation about the table's axis: every point of
    the axis stays where it is, and the rotation's angle is the difference of the angles."""
    motion = g.T_cam_obj(T_cam_table, b, T_obj_plate) @ g.inv_T(
        g.T_cam_obj(T_cam_table, a, T_obj_plate)
    )  # camera-frame motion of the object
    on_axis = g.transform_points(T_cam_table, [[0.0, 0.0, height]])
    np.testing.assert_allclose(g.transform_points(motion, on_axis), on_axis, atol=1e-8)
    turned = abs(np.angle(np.exp(1j * (b - a))))  # wrapped to [0, π]
    assert abs(g.rotation_angle(motion[:3, :3]) - turned) < 1e-6


@given(rigid(), rigid(), vec3, st.lists(angle, min_size=3, max_size=6))
def test_a_point_fixed_in_the_object_moves_on_a_circle_about_the_axis(
    T_cam_table: np.ndarray, T_obj_plate: np.ndarray, p_obj: np.ndarray, angles: list[float]
) -> None:
    """Seen from the table frame, it keeps its height and its distance from the axis."""
    T_table_cam = g.inv_T(T_cam_table)
    p_table = np.stack(
        [
            g.transform_points(T_table_cam @ g.T_cam_obj(T_cam_table, t, T_obj_plate), p_obj[None])[
                0
            ]
            for t in angles
        ]
    )
    np.testing.assert_allclose(p_table[:, 2], p_table[0, 2], atol=1e-8)
    r = np.linalg.norm(p_table[:, :2], axis=1)
    np.testing.assert_allclose(r, r[0], atol=1e-8)
    # The angle it turned through is the plate's.
    for t, q in zip(angles, p_table):
        if r[0] > 1e-3:
            turned = np.arctan2(q[1], q[0]) - np.arctan2(p_table[0, 1], p_table[0, 0])
            d = np.angle(np.exp(1j * (turned - (t - angles[0]))))
            assert abs(d) < 1e-6


@given(rigid(), rigid(), angle)
def test_pose_formula_matches_its_definition(
    T_cam_table: np.ndarray, T_obj_plate: np.ndarray, theta: float
) -> None:
    T = g.T_cam_obj(T_cam_table, theta, T_obj_plate)
    assert g.is_rigid(T)
    np.testing.assert_allclose(
        T,
        T_cam_table @ g.make_T(g.rot_z(theta), np.zeros(3)) @ np.linalg.inv(T_obj_plate),
        atol=1e-9,
    )
    # A full turn changes nothing (angles are unwrapped, the pose is periodic).
    np.testing.assert_allclose(
        g.T_cam_obj(T_cam_table, theta + 2 * np.pi, T_obj_plate), T, atol=1e-9
    )
    # The plate frame is the table frame at angle 0.
    np.testing.assert_allclose(g.T_cam_plate(T_cam_table, 0.0), T_cam_table, atol=1e-12)
    np.testing.assert_allclose(g.T_table_plate(theta)[:3, 3], 0.0)


@given(rigid(), angle, vec3)
def test_plate_origin_stays_at_the_table_origin(
    T_cam_table: np.ndarray, theta: float, p: np.ndarray
) -> None:
    """The axis passes through the table origin: points on it do not move."""
    on_axis = np.array([[0.0, 0.0, p[2]]])
    np.testing.assert_allclose(
        g.transform_points(g.T_cam_plate(T_cam_table, theta), on_axis),
        g.transform_points(T_cam_table, on_axis),
        atol=1e-9,
    )


def test_rot_axis_of_a_zero_axis_is_nan() -> None:
    assert np.isnan(g.rot_axis([0.0, 0.0, 0.0], 0.3)).all()


@given(rigid())
def test_quaternions_agree_with_scipy_and_keep_w_non_negative(T: np.ndarray) -> None:
    R = T[:3, :3]
    q = g.quat_from_R(R)
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    ref = np.array([w, x, y, z]) * (1.0 if w >= 0 else -1.0)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    assert np.allclose(q, ref, atol=1e-9) or abs(q[0]) < 1e-9  # w = 0: either sign is right
    assert np.allclose(g.R_from_quat(q), R, atol=1e-9)


@given(rigid(), rigid())
def test_quaternion_product_is_matrix_product(A: np.ndarray, B: np.ndarray) -> None:
    qa, qb = g.quat_from_R(A[:3, :3]), g.quat_from_R(B[:3, :3])
    assert np.allclose(g.R_from_quat(g.quat_mul(qa, qb)), A[:3, :3] @ B[:3, :3], atol=1e-9)
    assert np.allclose(g.R_from_quat(g.quat_conj(qa)), A[:3, :3].T, atol=1e-9)
