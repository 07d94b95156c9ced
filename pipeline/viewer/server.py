"""`ibr view`: a viser viewer of a workdir's last run, with the camera-path editor.

The scene: every registered camera as a frustum with its photo, the sparse points, the
proxy of the last run as its method previews it (Method.preview: Gaussians as splats, the
mesh, the planar proxies as pictures on their planes, the LDI as points) and the current
fly-through as a line. The GUI's "camera path" folder drives a PathEditor.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np

from ..core.cache import Cache
from ..core.errors import InputError
from ..geometry.camera import Camera
from .editor import PathEditor
from .keyframes import Keyframe

THUMBNAIL = 160  # pixels, longest side of the photos on the frustums


def _wxyz(c2w_rotation: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(c2w_rotation).as_quat()
    return np.array([w, x, y, z])


def last_run(workdir: Path) -> tuple[dict, dict]:
    """The workdir's last run.json and its artifacts by stage; InputError when it has
    no run that reached the proxy."""
    doc_path = Path(workdir) / "out" / "run.json"
    if not doc_path.is_file():
        raise InputError(f"{workdir}: no run here yet (no out/run.json); run `ibr run` first")
    doc = json.loads(doc_path.read_text())
    cache = Cache(workdir)
    arts = {}
    for s in doc["stages"]:
        if cache.verify(s["stage"], s["key"])[0] == "ok":
            arts[s["stage"]] = cache.load(s["stage"], s["key"])
    if "sfm" not in arts:
        raise InputError(f"{workdir}: the last run has no sfm model to show")
    return doc, arts


def build_scene(server, doc: dict, arts: dict) -> dict:
    """Add the cameras, points, proxy and path to a viser server; returns what was shown."""
    from ..core.registry import methods
    from ..stages.path import load_path
    from ..stages.sfm import read_sfm
    from ..stages.split import read_split

    sfm = read_sfm(arts["sfm"])
    test = set(read_split(arts["split"]).test) if "split" in arts else set()
    shown = {"cameras": 0, "points": 0, "proxy": None, "path_frames": 0}
    scale = 0.05 * sfm.radius
    server.scene.set_up_direction(tuple(float(v) for v in sfm.frame.up))
    for cam, img in sfm.iter_views(sfm.registered, max_size=THUMBNAIL):
        server.scene.add_camera_frustum(
            f"/cameras/{cam.name}", fov=np.radians(cam.fov_y_deg), aspect=cam.width / cam.height, scale=scale,
            image=np.clip(img * 255, 0, 255).astype(np.uint8), wxyz=_wxyz(cam.R.T), position=cam.center,
            color=(220, 40, 40) if cam.name in test else (30, 90, 200),
        )
        shown["cameras"] += 1
    xyz, rgb, _ = sfm.points
    if len(xyz):
        server.scene.add_point_cloud("/sparse_points", points=xyz.astype(np.float32), colors=rgb, point_size=0.01 * sfm.radius)
        shown["points"] = len(xyz)
    method = methods().get(doc["config"]["method"])
    if method is not None and method.preview is not None and method.proxy.name in arts:
        _add_preview(server, method.preview(arts), sfm.radius)
        shown["proxy"] = method.name
    if "path" in arts:
        path_cams, _ = load_path(arts["path"])
        pts = np.array([c.center for c in path_cams])
        server.scene.add_spline_catmull_rom("/path", pts, color=(40, 170, 60), thickness=0.004 * sfm.radius)
        shown["path_frames"] = len(path_cams)
    return shown


def _add_preview(server, preview, radius: float) -> None:
    if preview.points is not None:
        pts, cols = preview.points
        server.scene.add_point_cloud("/proxy/points", points=np.asarray(pts, np.float32), colors=np.asarray(cols, np.uint8), point_size=0.006 * radius)
    if preview.mesh is not None:
        import trimesh

        v, f, c = preview.mesh
        mesh = trimesh.Trimesh(vertices=v, faces=f, vertex_colors=np.column_stack([c, np.full(len(c), 255, np.uint8)]), process=False)
        server.scene.add_mesh_trimesh("/proxy/mesh", mesh)
    if preview.gaussians is not None:
        centers, cov, rgbs, opac = preview.gaussians
        server.scene.add_gaussian_splats("/proxy/gaussians", centers=np.asarray(centers, np.float32), covariances=np.asarray(cov, np.float32),
                                         rgbs=np.asarray(rgbs, np.float32), opacities=np.asarray(opac, np.float32))
    for i, (img, c2w, w, h) in enumerate(preview.images or []):
        server.scene.add_image(f"/proxy/planes/{i}", img, render_width=float(w), render_height=float(h), wxyz=_wxyz(c2w[:3, :3]), position=c2w[:3, 3])


class Viewer:
    """A running viewer: `url`, `editor`, and `stop()`."""

    def __init__(self, workdir: Path, port: int = 8080, host: str = "127.0.0.1"):
        import viser

        self.workdir = Path(workdir)
        doc, arts = last_run(self.workdir)
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.url = f"http://{host}:{self.server.get_port()}"
        self.shown = build_scene(self.server, doc, arts)
        self.editor = PathEditor(self.workdir)
        self._gui()
        from ..stages.sfm import read_sfm

        frame = read_sfm(arts["sfm"]).frame
        centroid = np.mean([c.center for c in read_sfm(arts["sfm"]).cameras], axis=0)

        @self.server.on_client_connect
        def _(client) -> None:
            # start behind and above the cameras, looking at the centre of interest
            away = centroid - frame.center
            client.camera.position = frame.center + 1.6 * away + 0.6 * frame.radius * frame.up
            client.camera.look_at = frame.center
            client.camera.up_direction = frame.up

    # -- the camera-path editor ------------------------------------------------------

    def _gui(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Camera path"):
            self.status = gui.add_markdown("Look around, then **Add view** for each keyframe.")
            add = gui.add_button("Add view")
            self.choice = gui.add_dropdown("Keyframe", ("(none)",))
            up, down, delete = gui.add_button("Move up"), gui.add_button("Move down"), gui.add_button("Delete")
            self.duration = gui.add_number("Duration (s)", 8.0, min=0.5, step=0.5)
            self.fps = gui.add_number("Frames per second", 30.0, min=1.0, step=1.0)
            preview, save, render = gui.add_button("Preview"), gui.add_button("Save"), gui.add_button("Render")

        @add.on_click
        def _(event) -> None:
            cam = event.client.camera
            self.editor.add(Keyframe.from_view(cam.position, cam.wxyz, cam.fov))
            self._refresh(len(self.editor.keyframes) - 1)

        @up.on_click
        def _(event) -> None:
            if self.editor.keyframes:
                self._refresh(self.editor.move(self._index(), -1))

        @down.on_click
        def _(event) -> None:
            if self.editor.keyframes:
                self._refresh(self.editor.move(self._index(), 1))

        @delete.on_click
        def _(event) -> None:
            if self.editor.keyframes:
                self.editor.delete(self._index())
                self._refresh(max(0, self._index() - 1))

        @preview.on_click
        def _(event) -> None:
            if len(self.editor.keyframes) < 2:
                self.status.content = "A preview needs at least 2 keyframes."
                return
            positions, rots, fovs = self.editor.frames(float(self.duration.value), float(self.fps.value))
            cam = event.client.camera
            for pos, R, fov in zip(positions, rots, fovs):
                cam.position, cam.wxyz, cam.fov = pos, _wxyz(R.T), np.radians(fov)
                time.sleep(1.0 / float(self.fps.value))

        @save.on_click
        def _(event) -> None:
            self._try(lambda: f"Saved to `{self.editor.save()}`: render it with `--set path.kind=file --set path.file=...`")

        @render.on_click
        def _(event) -> None:
            self.status.content = "Rendering ..."

            def work():
                self._try(lambda: f"Rendered: `{self.editor.render(float(self.duration.value), float(self.fps.value))}`")

            threading.Thread(target=work, daemon=True).start()

    def _try(self, action) -> None:
        try:
            self.status.content = action()
        except Exception as e:  # noqa: BLE001 - shown to the user in the panel
            self.status.content = f"**Failed:** {e}"

    def _index(self) -> int:
        labels = list(self.choice.options)
        return labels.index(self.choice.value) if self.choice.value in labels and self.editor.keyframes else 0

    def _refresh(self, selected: int) -> None:
        labels = [f"{i + 1}: at ({k.position[0]:.2f}, {k.position[1]:.2f}, {k.position[2]:.2f})" for i, k in enumerate(self.editor.keyframes)]
        self.choice.options = tuple(labels) or ("(none)",)
        if labels:
            self.choice.value = labels[min(selected, len(labels) - 1)]
        for i, k in enumerate(self.editor.keyframes):
            self.server.scene.add_camera_frustum(f"/keyframes/{i}", fov=np.radians(k.fov), aspect=16 / 9, scale=0.1,
                                                 wxyz=k.wxyz, position=k.position, color=(40, 170, 60))
        self.server.scene.add_spline_catmull_rom("/keyframes/line", np.array([k.position for k in self.editor.keyframes]),
                                                 color=(250, 150, 30)) if len(self.editor.keyframes) >= 2 else None
        self.status.content = f"{len(labels)} keyframe(s)."

    def stop(self) -> None:
        self.server.stop()
