"""The viewer's scene: the decoded hand mesh and the keypoint skeleton on a viser server,
a frame slider with play/pause for a keypoint file, and the live loop for a keypoint
stream (:func:`feed_lines`).

Positions are shown in metres (the decoder's mm times :data:`MM`), so viser's default
camera, grid and line widths fit a hand. Not thread-safe beyond what viser is: one thread
updates the scene (the play loop or the stream loop); GUI callbacks only set the frame.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import threading
import time

import numpy as np

from dhmlite.rig.hand import KEYPOINT_TO_JOINT, PARENTS

#: mm -> the scene's units (metres)
MM = 1e-3
SKIN = (226, 180, 150)
BONE = (40, 90, 200)
LBS = (60, 170, 90)


def skeleton_segments() -> np.ndarray:
    """``(B, 2)`` int: pairs of keypoint indices (child, parent) of the hand's bones, the
    rig's tree (:data:`dhmlite.rig.hand.PARENTS`) restricted to the 21 keypoints (a
    joint without a keypoint is skipped up to its nearest ancestor that has one)."""
    of_joint = {j: k for k, j in enumerate(KEYPOINT_TO_JOINT)}
    pairs = []
    for k, j in enumerate(KEYPOINT_TO_JOINT):
        p = PARENTS[j]
        while p >= 0 and p not in of_joint:
            p = PARENTS[p]
        if p >= 0:
            pairs.append((k, of_joint[p]))
    return np.asarray(pairs, dtype=np.int64)


def _drop_preconnects(record: logging.LogRecord) -> bool:
    """A logging filter: drop websockets' "opening handshake failed" for a connection closed
    before it sent a request (a browser's speculative preconnect; harmless), keep the rest."""
    exc = record.exc_info[1] if record.exc_info else None
    cause = getattr(exc, "__cause__", None)
    return not (record.getMessage() == "opening handshake failed" and cause is not None
                and "connection closed while reading HTTP request line" in str(cause))


class HandScene:
    """A viser server showing one hand.

    ``fast``: a :class:`~dhmlite.runtime.fast.FastDecoder` (its faces and rest mesh are
    shown until the first frame). :meth:`show` poses it: ``verts (V, 3)`` mm and
    ``keypoints (21, 3)`` mm (the skeleton drawn is these keypoints, the tracker's joint
    positions, bones as in the rig). :meth:`report` puts a bad frame's message in the
    page and on stderr. ``updates`` counts the frames shown.
    """

    def __init__(self, fast, host: str = "127.0.0.1", port: int = 8080, side: str = "right",
                 title: str = "dhmlite view", opacity: float = 1.0, baseline=None, err=None):
        import viser

        self.err = err  # None: sys.stderr at the time of the report
        logging.getLogger("websockets").setLevel(logging.WARNING)  # not a line per connection
        server_log = logging.getLogger("websockets.server")
        if _drop_preconnects not in server_log.filters:
            server_log.addFilter(_drop_preconnects)
        with contextlib.redirect_stdout(sys.stderr):  # viser's banner: stdout is the command's
            self.server = viser.ViserServer(host=host, port=port, label=title, verbose=False)
        self.server.scene.set_up_direction("+y")
        self.server.scene.add_light_hemisphere("/light", sky_color=(255, 255, 255), ground_color=(120, 110, 100),
                                               intensity=1.2)  # fmt: skip
        faces = fast.faces.cpu().numpy()
        if side == "left":
            faces = faces[:, ::-1].copy()  # mirrored meshes keep their outside out
        rest = fast.hand().verts.astype(np.float32)
        if side == "left":
            rest[:, 0] *= -1
        self.n_verts = fast.n_verts
        self.bones = skeleton_segments()
        self.mesh = self.server.scene.add_mesh_simple("/hand/mesh", rest * MM, faces, color=SKIN, side="double",
                                                      opacity=None if opacity >= 1 else opacity)  # fmt: skip
        self.baseline = baseline  # a FastDecoder without correctives, or None
        self.lbs_mesh = self.show_lbs = None
        if baseline is not None:
            self.lbs_mesh = self.server.scene.add_mesh_simple("/hand/lbs", rest * MM, faces, color=LBS,
                                                              opacity=0.45, side="double", visible=False)
        self.skeleton = self.server.scene.add_line_segments(
            "/hand/skeleton", np.zeros((len(self.bones), 2, 3), np.float32), BONE, thickness=0.0012)
        self.joints = self.server.scene.add_point_cloud(
            "/hand/joints", np.zeros((21, 3), np.float32), BONE, point_size=0.0018, point_shape="circle",
            precision="float32")
        self.skeleton.visible = self.joints.visible = False
        gui = self.server.gui
        self.show_mesh = gui.add_checkbox("mesh", True)
        self.show_skeleton = gui.add_checkbox("skeleton (keypoints)", True)
        if baseline is not None:
            self.show_lbs = gui.add_checkbox("LBS of the template (no correctives)", False)
            self.show_lbs.on_update(lambda _: setattr(self.lbs_mesh, "visible", self.show_lbs.value))
        self.opacity = gui.add_slider("mesh opacity", 0.1, 1.0, 0.05, float(min(max(opacity, 0.1), 1.0)))
        self.opacity.on_update(lambda _: setattr(self.mesh, "opacity",
                                                 None if self.opacity.value >= 1 else self.opacity.value))
        self.show_mesh.on_update(lambda _: setattr(self.mesh, "visible", self.show_mesh.value))
        self.show_skeleton.on_update(lambda _: self._skeleton_visible())
        self.snap = gui.add_button("screenshot (PNG)")
        self.snap.on_click(lambda event: self._send_screenshot(event.client))
        self.info = gui.add_markdown("waiting for frames")
        self.last_error = gui.add_markdown("")
        self.updates = 0
        self.errors: list[tuple[int, str]] = []
        self._has_keypoints = False
        self._stopped = threading.Event()
        self.server.on_client_connect(self.aim)

    # ------------------------------------------------------------------ camera
    def aim(self, client) -> None:
        """Point ``client``'s camera at the hand from the side of its palm plane (the
        direction of least spread of the mesh), at 1.6 times its extent."""
        v = np.asarray(self.mesh.vertices, dtype=np.float64)
        center = 0.5 * (v.min(0) + v.max(0))
        extent = float(np.ptp(v, axis=0).max())
        client.camera.look_at = center
        client.camera.position = center + self.view_direction * 1.6 * extent

    def camera_pose(self, fov: float = 0.7, aspect: float = 4 / 3, margin: float = 1.15):
        """``(wxyz (4,), position (3,))``: a camera (OpenCV axes: x right, y down, z forward,
        as viser's ``get_render`` takes it) on the palm side of the current mesh
        (:attr:`view_direction`), looking at its box centre with world +y up, far enough
        that the mesh's bounding sphere times ``margin`` fits a vertical field of view of
        ``fov`` rad at ``aspect`` (width / height)."""
        from viser.transforms import SO3

        v = np.asarray(self.mesh.vertices, dtype=np.float64)
        center = 0.5 * (v.min(0) + v.max(0))
        radius = margin * float(np.linalg.norm(v - center, axis=1).max())
        half = min(fov / 2, np.arctan(np.tan(fov / 2) * aspect))
        position = center + self.view_direction * radius / np.sin(half)
        z = center - position
        z /= np.linalg.norm(z)
        up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.95 else np.array([0.0, 0.0, 1.0])
        x = np.cross(z, up)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z], axis=1)
        return SO3.from_matrix(R).wxyz, position

    @property
    def view_direction(self) -> np.ndarray:
        v = np.asarray(self.mesh.vertices, dtype=np.float64)
        _, _, vt = np.linalg.svd(v - v.mean(0), full_matrices=False)
        n = vt[-1]
        return n if n[2] >= 0 else -n

    # ------------------------------------------------------------------ frames
    def show(self, verts: np.ndarray, keypoints: np.ndarray | None = None, label: str = "",
             lbs: np.ndarray | None = None) -> None:
        """Pose the scene: ``verts (V, 3)`` mm, ``keypoints (21, 3)`` mm or None, and ``lbs
        (V, 3)`` mm, the template by skinning alone (shown where a baseline was given)."""
        with self.server.atomic():
            self.mesh.vertices = np.asarray(verts, dtype=np.float32) * MM
            if lbs is not None and self.lbs_mesh is not None:
                self.lbs_mesh.vertices = np.asarray(lbs, dtype=np.float32) * MM
            if keypoints is not None:
                kp = np.asarray(keypoints, dtype=np.float32) * MM
                self.skeleton.points = kp[self.bones]
                self.joints.points = kp
                if not self._has_keypoints:
                    self._has_keypoints = True
                    self._skeleton_visible()
        self.server.flush()
        self.updates += 1
        if label:
            self.info.content = label

    def report(self, frame: int, message: str, prog: str = "dhmlite view") -> None:
        """A bad frame: on stderr and in the page; the scene keeps its last good frame."""
        self.errors.append((frame, message))
        print(f"{prog}: frame {frame}: {message}", file=self.err or sys.stderr, flush=True)
        self.last_error.content = f"**frame {frame}: skipped** ({len(self.errors)} bad so far): {message}"

    def _send_screenshot(self, client) -> None:
        """Render ``client``'s view at its canvas size and send it to that browser as a PNG
        download."""
        import io

        import matplotlib.image

        if client is None:
            return
        h, w = client.camera.image_height or 720, client.camera.image_width or 960
        img = client.get_render(h, w, transport_format="png", timeout=30)
        buf = io.BytesIO()
        matplotlib.image.imsave(buf, np.ascontiguousarray(img), format="png")
        client.send_file_download(f"dhmlite_view_{self.updates:06d}.png", buf.getvalue())

    def _skeleton_visible(self) -> None:
        on = self.show_skeleton.value and self._has_keypoints
        self.skeleton.visible = self.joints.visible = on

    def stop(self) -> None:
        self._stopped.set()
        with contextlib.redirect_stdout(sys.stderr):
            self.server.stop()

    # ------------------------------------------------------------------ a keypoint file
    def add_player(self, verts: np.ndarray, keypoints: np.ndarray, names: list[str], fps: float = 30.0,
                   lbs: np.ndarray | None = None):
        """A frame slider and play/pause over decoded frames ``verts (T, V, 3)`` mm (NaN rows:
        bad frames, reported when shown), their ``keypoints (T, 21, 3)`` mm and optionally
        ``lbs (T, V, 3)`` mm, the baseline's; shows frame 0. Returns the slider (set
        ``.value`` to step)."""
        T = len(verts)
        gui = self.server.gui
        slider = gui.add_slider("frame", 0, max(T - 1, 0), 1, 0, disabled=T < 2)
        play = gui.add_checkbox("play", False, disabled=T < 2)
        fps_in = gui.add_number("fps", float(fps), min=1.0, max=240.0, step=1.0)
        good = np.isfinite(verts).all(axis=(1, 2))
        self.errors_of_file = int((~good).sum())

        def show(i: int) -> None:
            i = int(i)
            if good[i]:
                self.show(verts[i], keypoints[i], f"frame **{i}** / {T - 1} ({names[i]})"
                          + (f"; {self.errors_of_file} bad frame(s) in the file" if self.errors_of_file else ""),
                          None if lbs is None else lbs[i])  # fmt: skip
            else:
                self.info.content = f"frame **{i}** / {T - 1} ({names[i]}): bad frame, not decoded"

        slider.on_update(lambda _: show(slider.value))

        def loop() -> None:
            while not self._stopped.is_set():
                if play.value and T > 1:
                    slider.value = (int(slider.value) + 1) % T  # on_update shows it
                    time.sleep(1.0 / max(1.0, float(fps_in.value)))
                else:
                    time.sleep(0.05)

        threading.Thread(target=loop, daemon=True, name="dhmlite-view-play").start()
        show(0)
        return slider


def feed_lines(stream, scene: HandScene, lines, prog: str = "dhmlite view") -> int:
    """The live path: decode each JSON line of ``lines`` with ``stream`` (a
    :class:`~dhmlite.runtime.stream.StreamDecoder`, the parsing and per-frame checks of
    ``dhmlite decode --keypoints -``) and show it in ``scene``; a bad line is reported
    (:meth:`HandScene.report`) and skipped, and the loop goes on. Blank lines are skipped.
    Returns the number of frames shown."""
    shown = 0
    t0 = time.perf_counter()
    for n, kp, v, msg, _ in stream.decode_lines(lines):
        if msg is not None:
            scene.report(n, msg, prog)
        else:
            lbs = None
            if scene.show_lbs is not None and scene.show_lbs.value:  # decoded only while shown
                import torch

                lbs = scene.baseline.from_keypoints(torch.as_tensor(kp[None], dtype=torch.float32),
                                                    side=stream.side)[0].numpy()  # fmt: skip
            shown += 1
            dt = time.perf_counter() - t0
            scene.show(v, kp, f"live: frame **{n}**, {shown} shown, {len(scene.errors)} bad, "
                       f"{shown / dt if dt > 0 else 0:.0f} frames/s", lbs)
    return shown
