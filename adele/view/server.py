"""The viewer's viser server: scene, GUI and the thread that keeps them up to date.

Scene (normalised coordinates, docs/conventions.md; viser cameras are OpenCV cameras too, so a c2w
matrix maps onto a frustum's pose unchanged):

- ``/mesh``: the mesh of the selected iteration, sent as binary glTF with vertex colours -- the baked
  albedo or the outward normal mapped to RGB (GUI "Colour");
- ``/cameras/NNNN``: a frustum per training camera with its image as a thumbnail (GUI "Show cameras");
- the scene's up axis is the training cameras' mean image-up direction and a new browser tab starts
  behind and above the first training camera (:data:`INITIAL_DISTANCE`, :data:`INITIAL_LIFT`), looking at
  the origin with its vertical field of view.

GUI: the iteration, vertex and face counts of the mesh on screen (also in :attr:`MeshViewer.state`), the
colour mode, visibility toggles, a slider over the source's iterations (checkpoints, or the snapshots of a
live training run) and a "Test view" panel with the ground-truth image beside its render at the selected
iteration.

The *source* (:mod:`adele.view.run_source`, :mod:`adele.view.live`) provides:

- ``iterations() -> list[int]`` (ascending), ``mesh(iteration) -> MeshSnapshot | None``;
- ``view_names: list[str]``, ``gt(k) -> uint8 [H,W,3]``, ``render(iteration, k) -> uint8 [H,W,3] | None``.

GUI callbacks only record what is wanted and wake one worker thread, which fetches snapshots (the slow
part for a run directory: extraction and albedo of a checkpoint), encodes them and sends them; while it
works, newer requests replace older ones, so dragging the slider never queues up work.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import threading
import time
from typing import Optional

import numpy as np
import torch

from adele.view import require_viser
from adele.view.snapshot import COLOR_MODES
from adele.numfmt import nearest_int

log = logging.getLogger("adele.view")

THUMBNAIL_MAX_SIDE = 96  # pixels of the longer side of the frustums' image thumbnails
# a new tab's camera: INITIAL_DISTANCE x the first training camera's distance from the origin, in the direction
# of that camera lifted by INITIAL_LIFT x the up axis (so that its frustum is not in front of the object)
INITIAL_DISTANCE = 1.4
INITIAL_LIFT = 1.0


def side_by_side(left: np.ndarray, right: Optional[np.ndarray], gap: int = 4) -> np.ndarray:
    """[H,W,3] uint8 images -> [H, 2W + gap, 3] with a white gap; ``right`` None leaves its half grey."""
    if right is None:
        right = np.full_like(left, 128)
    h = max(left.shape[0], right.shape[0])

    def pad(x):
        return np.pad(x, ((0, h - x.shape[0]), (0, 0), (0, 0)), constant_values=255)

    return np.concatenate([pad(left), np.full((h, gap, 3), 255, np.uint8), pad(right)], 1)


def thumbnails(images: torch.Tensor, max_side: int = THUMBNAIL_MAX_SIDE) -> np.ndarray:
    """[N,H,W,3] float images in [0,1] -> [N,h,w,3] uint8, area-downscaled to at most ``max_side`` pixels."""
    from adele.data.scene import downscale_images
    from adele.eval.video import to_uint8

    H, W = images.shape[1:3]
    s = min(1.0, max_side / max(H, W))
    if s < 1.0:
        images = downscale_images(images.float(), (max(1, nearest_int(H * s)), max(1, nearest_int(W * s))))
    return to_uint8(images)


def vertical_fov(cams) -> float:
    """Vertical field of view in radians of the first of ``cams`` (2 atan(H / 2 fy))."""
    return 2.0 * math.atan(cams.height / (2.0 * float(cams.K[0, 1, 1])))


def check_bindable(host: str) -> None:
    """OSError naming ``host`` unless a TCP socket can bind to it (viser would retry ports forever)."""
    import socket

    try:
        infos = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)
    except socket.gaierror as e:
        raise OSError(f"unknown host {host!r}: {e}") from None
    fam, typ, proto, _, addr = infos[0]
    with socket.socket(fam, typ, proto) as s:
        try:
            s.bind(addr)
        except OSError as e:
            raise OSError(f"cannot bind to {host!r}: {e.strerror or e}") from None


class MeshViewer:
    """A viser server showing ``source``'s meshes and the training cameras ``train_cams``
    (:class:`adele.cameras.Cameras`, with ``train_images`` [N,H,W,3] as thumbnails when given).
    Binds ``host``:``port`` (the next free port when it is taken; 0 = any free port)."""

    def __init__(self, source, train_cams, train_images: Optional[torch.Tensor] = None, host: str = "127.0.0.1",
                 port: int = 8080, title: str = "adele"):
        viser = require_viser()
        from adele.eval.orbit import scene_up

        check_bindable(host)
        self.source = source
        with contextlib.redirect_stdout(io.StringIO()):  # viser's own URL banner: the callers print one line
            self.server = viser.ViserServer(host=host, port=port, label=title, verbose=False)
        self.host = host
        self.state: dict = {}  # the mesh on screen: iteration, num_vertices, num_faces, mode
        self.mesh_handle = None
        self._shown_mesh = None  # (iteration, mode) on screen
        self._shown_panel = None  # (iteration, view) in the panel
        self._cv = threading.Condition()
        self._requested = 0
        self._done = 0
        self._stop = False
        self.errors: list = []
        self.worker_cpu_s = 0.0  # CPU seconds of the worker thread (encoding and sending meshes and images)

        up = scene_up(train_cams).tolist()
        self.server.scene.set_up_direction(tuple(up))
        cam = self.server.initial_camera
        c0 = train_cams.centers[0].double()
        d0 = torch.nn.functional.normalize(c0, dim=0) + INITIAL_LIFT * torch.tensor(up, dtype=torch.float64)
        cam.position = tuple((INITIAL_DISTANCE * c0.norm() * torch.nn.functional.normalize(d0, dim=0)).tolist())
        cam.look_at = (0.0, 0.0, 0.0)
        cam.up = tuple(up)
        cam.fov = vertical_fov(train_cams)
        self._frustums = self._add_frustums(viser, train_cams, train_images)
        self._build_gui()
        self._thread = threading.Thread(target=self._loop, name="adele-viewer", daemon=True)
        self._thread.start()
        self.request()

    # ------------------------------------------------------------------------------------------ setup
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = "localhost" if self.host in ("0.0.0.0", "::") else self.host
        return f"http://{host}:{self.port}"

    def _add_frustums(self, viser, cams, images) -> list:
        dist = cams.centers.norm(dim=-1).mean().item()
        thumbs = thumbnails(images) if images is not None else None
        fov = vertical_fov(cams)
        out = []
        for i in range(len(cams)):
            c2w = cams.c2w[i].double().numpy()
            out.append(self.server.scene.add_camera_frustum(
                f"/cameras/{i:04d}", fov=fov, aspect=cams.width / cams.height, scale=0.05 * dist,
                thickness=1.5, thickness_units="screen", color=(60, 60, 60),
                image=None if thumbs is None else thumbs[i], format="jpeg",
                wxyz=viser.transforms.SO3.from_matrix(c2w[:3, :3]).wxyz, position=c2w[:3, 3]))
        return out

    def _build_gui(self) -> None:
        gui = self.server.gui
        self.gui_info = gui.add_markdown("loading ...")
        self.gui_mode = gui.add_dropdown("Colour", COLOR_MODES, initial_value=COLOR_MODES[0])
        self.gui_show_mesh = gui.add_checkbox("Show mesh", True)
        self.gui_show_cams = gui.add_checkbox("Show cameras", True)
        n = len(self.source.iterations())
        self.gui_iter = gui.add_slider("Checkpoint", min=0, max=max(n - 1, 0), step=1, initial_value=max(n - 1, 0),
                                       hint="iteration of the mesh shown (a checkpoint or live snapshot)")
        self.gui_view = self.gui_image = None
        names = list(self.source.view_names)
        if names:
            with gui.add_folder("Test view"):
                self.gui_view = gui.add_dropdown("View", names, initial_value=names[0])
                self.gui_image = gui.add_image(side_by_side(self.source.gt(0), None), label="GT | render")
            self.gui_view.on_update(lambda _: self.request())

        self.gui_mode.on_update(lambda _: self.request())
        self.gui_iter.on_update(lambda _: self.request())

        @self.gui_show_mesh.on_update
        def _(_):
            if self.mesh_handle is not None:
                self.mesh_handle.visible = self.gui_show_mesh.value

        @self.gui_show_cams.on_update
        def _(_):
            for h in self._frustums:
                h.visible = self.gui_show_cams.value

    # -------------------------------------------------------------------------------------- updates
    def request(self) -> None:
        """Ask the worker to bring the scene and panel up to the GUI's selection (non-blocking)."""
        with self._cv:
            self._requested += 1
            self._cv.notify_all()

    def refresh(self) -> None:
        """The source has a new iteration: extend the slider, follow it when the slider was at the end."""
        n = len(self.source.iterations())
        at_end = self.gui_iter.value >= self.gui_iter.max
        if n - 1 > self.gui_iter.max:
            self.gui_iter.max = n - 1
        if at_end and n:
            self.gui_iter.value = n - 1  # (its callback requests an update)
        self.request()

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until every request made so far is on screen (tests); False on timeout."""
        with self._cv:
            target = self._requested
            return self._cv.wait_for(lambda: self._done >= target or self._stop, timeout)

    def _loop(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._requested > self._done or self._stop)
                if self._stop:
                    return
                target = self._requested
            t0 = time.thread_time()
            try:
                self._apply()
            except Exception as e:  # noqa: BLE001 -- keep serving; the error is shown and kept
                log.warning("viewer update failed: %s: %s", type(e).__name__, e)
                self.errors.append(e)
                self.gui_info.content = f"update failed: {type(e).__name__}: {e}"
            self.worker_cpu_s += time.thread_time() - t0
            with self._cv:
                self._done = max(self._done, target)
                self._cv.notify_all()

    def _apply(self) -> None:
        its = self.source.iterations()
        if not its:
            self.gui_info.content = "waiting for the first mesh ..."
            return
        it = its[min(int(self.gui_iter.value), len(its) - 1)]
        mode = self.gui_mode.value
        if self._shown_mesh != (it, mode):
            self.gui_info.content = f"loading iteration {it} ..."
            snap = self.source.mesh(it)
            if snap is None or snap.num_faces == 0:
                if self.mesh_handle is not None:
                    self.mesh_handle.remove()
                    self.mesh_handle = None
                self.state = {"iteration": it, "num_vertices": 0, "num_faces": 0, "mode": mode}
                self.gui_info.content = f"**iteration {it}**: empty mesh"
            else:
                self.mesh_handle = self.server.scene.add_glb("/mesh", snap.glb(mode), visible=self.gui_show_mesh.value)
                self.state = {"iteration": it, "num_vertices": snap.num_vertices, "num_faces": snap.num_faces,
                              "mode": mode}
                self.gui_info.content = (f"**iteration {it}** · {snap.num_vertices} vertices · "
                                         f"{snap.num_faces} faces")
            self._shown_mesh = (it, mode)
        if self.gui_view is not None:
            k = list(self.source.view_names).index(self.gui_view.value)
            if self._shown_panel != (it, k):
                r = self.source.render(it, k)
                self.gui_image.image = side_by_side(self.source.gt(k), r)
                self._shown_panel = (it, k) if r is not None else None  # (live: a render comes with the next mesh)

    def selected_view(self) -> Optional[int]:
        """Index of the test view chosen in the panel (None without test views)."""
        if self.gui_view is None:
            return None
        return list(self.source.view_names).index(self.gui_view.value)

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._thread.join(timeout=10)
        self.server.stop()
