"""Viewer: starts on localhost over a written folder and serves its page; read-back of the folder."""

import socket
import time
import urllib.request

import numpy as np
import pytest
from test_outputs import _rec

from monst3r_jax.outputs import read_output_folder, write_output_folder


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_read_back(tmp_path):
    rec = _rec()
    out = write_output_folder(tmp_path / "o", rec, glb=False, colmap=False, report=False)
    back = read_output_folder(out)
    np.testing.assert_allclose(back.c2w, rec.c2w, atol=1e-9)
    np.testing.assert_allclose(back.depths, rec.depths, rtol=1e-6)
    np.testing.assert_allclose(back.conf, rec.conf, rtol=1e-5)
    np.testing.assert_array_equal(back.dynamic_masks, rec.dynamic_masks)
    with pytest.raises(FileNotFoundError, match="pred_traj.txt"):
        read_output_folder(tmp_path)


def test_viewer_serves_page(tmp_path):
    pytest.importorskip("viser")
    from monst3r_jax.viewer import serve

    out = write_output_folder(tmp_path / "o", _rec(), glb=False, colmap=False, report=False)
    port = _free_port()
    server = serve(out, port=port, block=False)
    try:
        body = b""
        for _ in range(50):
            try:
                body = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2).read()
                break
            except OSError:
                time.sleep(0.1)
        assert b"<html" in body.lower() or b"<!doctype" in body.lower()
    finally:
        server.stop()


def test_viewer_announces_the_port_it_bound(tmp_path):
    pytest.importorskip("viser")
    from monst3r_jax.viewer import serve

    out = write_output_folder(tmp_path / "o", _rec(), glb=False, colmap=False, report=False)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        urls = []
        server = serve(out, port=port, block=False, on_ready=urls.append)
        try:
            assert urls == [f"http://127.0.0.1:{server.get_port()}"] and server.get_port() != port
        finally:
            server.stop()


def test_play_steps_the_frame_slider():
    viser = pytest.importorskip("viser")
    from monst3r_jax.viewer import build_scene

    server = viser.ViserServer(port=_free_port(), verbose=False)
    try:
        gui_time, _, gui_play = build_scene(server, _rec())
        assert gui_time.value == 0
        gui_play.value = True
        for _ in range(100):
            if gui_time.value != 0:
                break
            time.sleep(0.05)
        assert gui_time.value != 0
    finally:
        server.stop()


def test_fitted_view_sees_the_scene():
    from monst3r_jax.viewer import fitted_view

    c2w = np.tile(np.eye(4), (3, 1, 1))
    c2w[:, 0, 3] = [0.0, 0.1, 0.2]
    pts = np.random.default_rng(0).normal([0, 0, 5], 1.0, (1000, 3))  # in front of the cameras (+z)
    pos, look, up = fitted_view(c2w, pts)
    np.testing.assert_allclose(look, np.median(pts, 0))
    assert pos[2] < 0 and pos[1] < 0  # behind camera 0 and above it (y is down)
    np.testing.assert_allclose(up, [0, -1, 0])
    inside = np.linalg.norm(pts - look, axis=1) < np.linalg.norm(pos - look)
    assert inside.mean() > 0.95
