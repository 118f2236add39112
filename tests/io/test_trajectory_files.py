"""TUM trajectory / intrinsics files: both quaternion orders, official pred_traj format, atomic writes."""

import numpy as np
import pytest
from conftest import shared_path
from scipy.spatial.transform import Rotation

from monst3r_jax.io.trajectory_files import (
    c2w_to_tum_rows,
    format_tum,
    read_intrinsics,
    read_tum,
    tum_rows_to_c2w,
    write_intrinsics,
    write_tum,
)


def _c2w(n=6, seed=0):
    rng = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    out[:, :3, 3] = rng.normal(size=(n, 3))
    return out


@pytest.mark.parametrize("order", ["wxyz", "xyzw"])
def test_roundtrip_both_orders(tmp_path, order):
    c2w = _c2w()
    ts = np.array([0.5, 1.25, 2.0, 3.0, 4.0, 5.0])
    write_tum(tmp_path / "t.txt", c2w, ts, quat_order=order)
    back, t2 = read_tum(tmp_path / "t.txt", quat_order=order)
    np.testing.assert_allclose(back, c2w, atol=1e-14)  # repr floats round-trip exactly up to the quat maths
    np.testing.assert_array_equal(t2, ts)
    assert list(tmp_path.iterdir()) == [tmp_path / "t.txt"]  # no temp file left behind


def test_official_pred_traj_line_format():
    c2w = np.eye(4)[None].repeat(2, 0)
    c2w[1, :3, 3] = [0.1, -2.0, 3.5]
    c2w[1, :3, :3] = Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()
    lines = format_tum(c2w).splitlines()
    assert lines[0] == "0.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0"  # t x y z qw qx qy qz, str() floats
    v = [float(x) for x in lines[1].split()]
    assert v[:4] == [1.0, 0.1, -2.0, 3.5]
    np.testing.assert_allclose(v[4:], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-15)
    assert lines[1].split()[1] == str(0.1)


def test_vo_fixture_tum_rows_are_scalar_first():
    d = np.load(shared_path("bench", "functions.npz"))
    np.testing.assert_allclose(tum_rows_to_c2w(d["vo_pred_tum"], "wxyz"), d["vo_pred_c2w"], atol=1e-12)
    rows = c2w_to_tum_rows(d["vo_gt_c2w"], "wxyz")
    np.testing.assert_allclose(rows[:, :3], d["vo_gt_tum"][:, :3], atol=0)
    q_ref = d["vo_gt_tum"][:, 3:] * np.sign(d["vo_gt_tum"][:, 3:4])  # same sign convention (qw >= 0)
    np.testing.assert_allclose(rows[:, 3:], q_ref, atol=1e-12)


def test_wrong_order_misreads_rotation(tmp_path):
    """The documented pitfall: pred_traj.txt (wxyz) read as standard TUM (xyzw) gives other rotations."""
    c2w = _c2w(4, seed=1)
    write_tum(tmp_path / "pred_traj.txt", c2w, quat_order="wxyz")
    wrong, _ = read_tum(tmp_path / "pred_traj.txt", quat_order="xyzw")
    np.testing.assert_allclose(wrong[:, :3, 3], c2w[:, :3, 3])
    assert np.abs(wrong[:, :3, :3] - c2w[:, :3, :3]).max() > 0.1


def test_intrinsics_roundtrip_format(tmp_path):
    K = np.array([[[200.123456789, 0, 128], [0, 200.123456789, 72], [0, 0, 1]]] * 3)
    write_intrinsics(tmp_path / "pred_intrinsics.txt", K)
    text = (tmp_path / "pred_intrinsics.txt").read_text().splitlines()
    assert len(text) == 3
    assert text[0] == "200.123457 0.000000 128.000000 0.000000 200.123457 72.000000 0.000000 0.000000 1.000000"
    np.testing.assert_allclose(read_intrinsics(tmp_path / "pred_intrinsics.txt"), K, atol=5e-7)


def test_reader_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        read_tum(tmp_path / "nope.txt")
    p = tmp_path / "bad.txt"
    p.write_text("# comment\n0 1 2 3 1 0 0\n")
    with pytest.raises(ValueError, match="bad.txt:2: expected 8 values"):
        read_tum(p)
    p.write_text("0 1 2 3 0 0 0 0\n")
    with pytest.raises(ValueError, match="zero or non-finite quaternion"):
        read_tum(p)
    with pytest.raises(ValueError, match="quat_order"):
        read_tum(p, quat_order="wxzy")
    with pytest.raises(ValueError, match=r"\(N,4,4\)"):
        write_tum(tmp_path / "x.txt", np.eye(4))


def test_numpy_quaternions_match_scipy_including_half_turns():
    from scipy.spatial.transform import Rotation

    from monst3r_jax.io.trajectory_files import quat_xyzw_to_rotmat, rotmat_to_quat_xyzw

    rots = Rotation.random(500, random_state=3)
    # the branches other than "1 + trace largest": half turns about the axes and near them, and the identity
    axes = np.concatenate([np.eye(3), np.random.default_rng(4).normal(size=(20, 3))])
    half = Rotation.from_rotvec((np.pi - 1e-9) * axes / np.linalg.norm(axes, axis=1, keepdims=True))
    R = np.concatenate([rots.as_matrix(), half.as_matrix(), np.eye(3)[None], Rotation.from_rotvec(
        [[np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi]]).as_matrix()])
    q = rotmat_to_quat_xyzw(R)
    ref = Rotation.from_matrix(R).as_quat()
    ref = np.where(ref[:, 3:] < 0, -ref, ref)
    # q and -q are one rotation; at a half turn (w = 0) either sign is right
    err = np.minimum(np.abs(q - ref).max(1), np.abs(q + ref).max(1))
    assert err.max() < 1e-12 and (q[:, 3] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(quat_xyzw_to_rotmat(q), R, atol=1e-12)
    np.testing.assert_allclose(quat_xyzw_to_rotmat(ref * 3.0), R, atol=1e-12)  # normalised on the way in
