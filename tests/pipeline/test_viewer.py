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
