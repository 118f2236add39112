"""4D viewer for an output folder, built on viser (optional dependency: `pip install monst3r-jax[viewer]`).

Shows a time slider over frames (and a play checkbox that steps it), the static points of all frames
accumulated, the dynamic points of the current frame, camera frustums (the current one highlighted) and a
confidence threshold slider (on the raw confidence, like the official viewer's threshold on log
confidence). A new browser tab starts from a view fitted to the scene (`fitted_view`).
"""

from __future__ import annotations

import threading

import numpy as np

from monst3r_jax.io.trajectory_files import rotmat_to_quat_xyzw
from monst3r_jax.outputs import Reconstruction, read_output_folder


def _subsample(mask: np.ndarray, max_points: int, rng: np.random.Generator) -> np.ndarray:
    idx = np.flatnonzero(mask)
    if len(idx) > max_points:
        idx = np.sort(rng.choice(idx, max_points, replace=False))
    return idx


def build_scene(server, rec: Reconstruction, conf_threshold: float = 1.105, max_static_points: int = 300_000,
                point_size: float = 0.004):
    """Populate a `viser.ViserServer` with `rec`; returns the GUI handles (time, conf, play)."""
    n, h, w = rec.depths.shape
    world = rec.world_points().reshape(n, h * w, 3).astype(np.float32)
    colors = rec.images.reshape(n, h * w, 3)
    dyn = rec.dynamic_masks.reshape(n, h * w)
    conf = rec.conf.reshape(n, h * w)
    rng = np.random.default_rng(0)
    wxyz = rotmat_to_quat_xyzw(rec.c2w[:, :3, :3])[:, [3, 0, 1, 2]]
    fov = 2 * np.arctan2(h / 2, rec.intrinsics[:, 1, 1])

    gui_time = server.gui.add_slider("frame", min=0, max=n - 1, step=1, initial_value=0)
    gui_conf = server.gui.add_slider("min confidence", min=1.0, max=float(max(conf.max(), 1.5)), step=0.05,
                                     initial_value=conf_threshold)
    frustums = [server.scene.add_camera_frustum(f"/cameras/{i}", fov=float(fov[i]), aspect=w / h, scale=0.03,
                                                wxyz=wxyz[i], position=rec.c2w[i, :3, 3], color=(120, 120, 120))
                for i in range(n)]

    def redraw_static() -> None:
        keep = (conf > gui_conf.value) & ~dyn
        flat = _subsample(keep.reshape(-1), max_static_points, rng)
        pts, cols = world.reshape(-1, 3)[flat], colors.reshape(-1, 3)[flat]
        server.scene.add_point_cloud("/static", pts, cols, point_size=point_size)

    def redraw_frame() -> None:
        t = int(gui_time.value)
        keep = (conf[t] > gui_conf.value) & dyn[t]
        server.scene.add_point_cloud("/dynamic", world[t][keep], colors[t][keep], point_size=point_size)
        for i, f in enumerate(frustums):
            f.color = (255, 60, 60) if i == t else (120, 120, 120)

    gui_time.on_update(lambda _: redraw_frame())
    gui_conf.on_update(lambda _: (redraw_static(), redraw_frame()))
    redraw_static()
    redraw_frame()
    position, look_at, up = fitted_view(rec.c2w, world.reshape(-1, 3)[conf.reshape(-1) > conf_threshold])

    def fit(client) -> None:
        client.camera.position, client.camera.look_at, client.camera.up_direction = position, look_at, up

    server.on_client_connect(fit)
    gui_play = server.gui.add_checkbox("play", initial_value=False)
    gui_fps = server.gui.add_slider("frames per second", min=1, max=30, step=1, initial_value=8)
    threading.Thread(target=_player, args=(server, gui_play, gui_fps, gui_time, n), daemon=True).start()
    return gui_time, gui_conf, gui_play


def fitted_view(c2w: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(position, look_at, up) of a first view that shows the whole scene: behind and above frame 0's
    camera, looking at the median of ``points`` (M, 3) (the cameras' centre when empty), up = camera 0's -y
    (OpenCV cameras look along +z with y down)."""
    c2w = np.asarray(c2w, np.float64)
    pts = np.asarray(points, np.float64)
    pts = pts[np.isfinite(pts).all(1)] if len(pts) else pts
    centre = np.median(pts, 0) if len(pts) else c2w[:, :3, 3].mean(0)
    spread = np.percentile(np.linalg.norm(pts - centre, axis=1), 90) if len(pts) else 1.0
    cams = np.linalg.norm(c2w[:, :3, 3] - centre, axis=1).max()
    dist = 1.5 * max(spread, cams, 1e-6)
    fwd, up = c2w[0, :3, 2], -c2w[0, :3, 1]
    position = centre - dist * fwd + 0.3 * dist * up
    return position, centre, up


def _server_alive(server) -> bool:
    # viser has no public "stopped" flag: its server thread ends on stop() (no such attribute: assume alive)
    thread = getattr(getattr(server, "_websock_server", None), "_server_thread", None)
    return thread is None or thread.is_alive()


def _player(server, play, fps, gui_time, n: int) -> None:
    """Advance the frame slider while 'play' is checked; ends with the server."""
    import time

    while True:
        time.sleep(1.0 / max(float(fps.value), 1.0))
        if not _server_alive(server):
            return
        try:
            if play.value:
                gui_time.value = (int(gui_time.value) + 1) % n
        except Exception:  # noqa: BLE001 - the server is gone
            return


VIEWER_EXTRA = "the viewer needs viser: pip install 'monst3r-jax[viewer]'"


def serve(folder, host: str = "127.0.0.1", port: int = 8080, block: bool = True, on_ready=None):
    """Start the viewer on `folder`; returns the server when `block` is False.

    on_ready(url) is called once the server listens, with the port viser really bound (it moves to the
    next free one when ``port`` is taken). Raises ImportError naming the ``[viewer]`` extra without viser."""
    try:
        import viser
    except ImportError:
        raise ImportError(VIEWER_EXTRA) from None
    rec = read_output_folder(folder)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    build_scene(server, rec)
    if on_ready is not None:
        on_ready(f"http://{server.get_host()}:{server.get_port()}")
    if block:
        server.sleep_forever()
    return server
