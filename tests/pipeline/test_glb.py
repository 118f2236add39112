"""glTF binary writer: read back by trimesh (an independent reader) and by `glb.read_glb`, values compared."""

import json
import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from monst3r_jax.glb import read_glb, write_glb
from monst3r_jax.outputs import Reconstruction, camera_cone, glb_anchor, write_output_folder


def test_points_and_meshes_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(101, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (101, 3), dtype=np.uint8)
    verts = rng.normal(size=(5, 3))
    faces = np.array([[0, 1, 2], [0, 2, 3], [1, 3, 4]])
    path = write_glb(tmp_path / "s.glb", points=[(xyz, rgb)], meshes=[(verts, faces, np.array([10, 20, 30], np.uint8))])
    raw = path.read_bytes()
    assert raw[:4] == b"glTF" and struct.unpack_from("<I", raw, 8)[0] == len(raw) and len(raw) % 4 == 0
    jlen = struct.unpack_from("<I", raw, 12)[0]
    doc = json.loads(raw[20:20 + jlen])
    pos = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    np.testing.assert_allclose(pos["min"], xyz.min(0), rtol=1e-6)  # required by the spec for POSITION
    np.testing.assert_allclose(pos["max"], xyz.max(0), rtol=1e-6)
    assert all(v["byteOffset"] % 4 == 0 for v in doc["bufferViews"])

    ours = read_glb(path)
    np.testing.assert_array_equal(ours[0]["POSITION"], xyz)
    np.testing.assert_array_equal(ours[0]["COLOR_0"][:, :3], rgb)
    assert (ours[0]["COLOR_0"][:, 3] == 255).all() and ours[0]["mode"] == 0 and ours[0]["indices"] is None
    np.testing.assert_array_equal(ours[1]["indices"], faces)
    np.testing.assert_allclose(ours[1]["POSITION"], verts, rtol=1e-6)

    import trimesh  # a dev dependency: an independent glTF reader
    scene = trimesh.load(path)
    geoms = list(scene.geometry.values())
    assert len(geoms) == 2
    cloud = next(g for g in geoms if isinstance(g, trimesh.PointCloud))
    mesh = next(g for g in geoms if isinstance(g, trimesh.Trimesh))
    np.testing.assert_allclose(cloud.vertices, xyz, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], rgb)
    np.testing.assert_allclose(mesh.vertices, verts, rtol=1e-6)
    np.testing.assert_array_equal(mesh.faces, faces)


def test_bad_input_names_the_problem(tmp_path):
    with pytest.raises(ValueError, match="point set 0 positions"):
        write_glb(tmp_path / "a.glb", points=[(np.zeros((4, 2)), np.zeros((4, 3), np.uint8))])
    with pytest.raises(ValueError, match="colours must be uint8"):
        write_glb(tmp_path / "a.glb", points=[(np.zeros((4, 3)), np.zeros((4, 3)))])
    with pytest.raises(ValueError, match="non-finite"):
        write_glb(tmp_path / "a.glb", points=[(np.full((4, 3), np.nan), np.zeros((4, 3), np.uint8))])
    with pytest.raises(ValueError, match="outside 0..2"):
        write_glb(tmp_path / "a.glb", meshes=[(np.zeros((3, 3)), np.array([[0, 1, 3]]), np.zeros(3, np.uint8))])
    with pytest.raises(ValueError, match="nothing to write"):
        write_glb(tmp_path / "a.glb")
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_camera_cone_geometry():
    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()
    c2w[:3, 3] = [1.0, 2.0, -0.5]
    v, f = camera_cone(c2w, 0.2)
    np.testing.assert_allclose(v[0], c2w[:3, 3], atol=1e-12)  # apex at the optical centre
    cam = (v - c2w[:3, 3]) @ c2w[:3, :3]  # back to camera coordinates
    np.testing.assert_allclose(cam[1:, 2], 0.2, atol=1e-12)  # base one size along +z (viewing direction)
    np.testing.assert_allclose(np.linalg.norm(cam[1:5, :2], axis=1), 0.1, atol=1e-12)
    # outward normals: side faces point away from the axis, the base faces along +z
    n = np.cross(cam[f[:, 1]] - cam[f[:, 0]], cam[f[:, 2]] - cam[f[:, 0]])
    centroid = cam[f].mean(1)
    assert (np.einsum("fi,fi->f", n[:4], centroid[:4] - [0, 0, 0.1]) > 0).all() and (n[4:, 2] > 0).all()


def test_output_folder_scene(tmp_path):
    rng = np.random.default_rng(1)
    n, h, w = 3, 8, 10
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, :3, :3] = Rotation.random(n, random_state=1).as_matrix()
    c2w[:, :3, 3] = rng.normal(size=(n, 3))
    k = np.tile(np.array([[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]]), (n, 1, 1))
    conf = 1 + rng.random((n, h, w)) * 3
    rec = Reconstruction(images=rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8), c2w=c2w, intrinsics=k,
                         depths=1 + rng.random((n, h, w)), conf=conf, init_conf=conf, dynamic_masks=np.zeros((n, h, w),
                                                                                                           bool))
    out = write_output_folder(tmp_path / "o", rec, colmap=False, report=False)
    meshes = read_glb(out / "scene.glb")
    assert [m["mode"] for m in meshes] == [0] + [4] * n
    keep = rec.init_conf > 1.1
    T = glb_anchor(c2w[0])
    want = rec.world_points()[keep] @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(meshes[0]["POSITION"], want, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(meshes[0]["COLOR_0"][:, :3], rec.images[keep])
    # the official demo's anchor: frame 0's camera at the origin, x and y negated, viewing along +z
    np.testing.assert_allclose(T[:3, :3] @ c2w[0, :3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    np.testing.assert_allclose(meshes[1]["POSITION"][0], 0.0, atol=1e-6)
    np.testing.assert_allclose(meshes[1]["POSITION"][1:, 2], 0.05, atol=1e-6)
    assert not (meshes[1]["COLOR_0"] == meshes[-1]["COLOR_0"]).all()  # cones coloured by frame
