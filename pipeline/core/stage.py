"""The two declarations everything else is built from: a `Stage` and a `Method`.

A stage is one node of the DAG: a name, a version (bump it when the output's meaning
changes), a frozen parameter dataclass (pipeline.core.params), the stages it needs and a
`run(ctx)` that reads its inputs' artifacts and writes files into `ctx.out`.

A method is one image-based-rendering family (planar, mesh, ldi, gs, ...): the stage that
fits its proxy, and the renderer that draws the proxy from any camera. Methods live in
`pipeline/methods/<name>/__init__.py` as a module-level `METHOD` and are discovered by
pipeline.core.registry; nothing else lists them.

Two symbolic inputs let the shared stages work with any method:
- ``PROXY``: the run's proxy stage (planar, mesh, ldi, gaussians, ...);
- ``RENDERER``: every stage the method's renderer reads (its proxy stage and
  `Method.render_inputs`); stages that render (video, evaluate) need it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Protocol

from .cache import Artifact
from .params import build_params

if TYPE_CHECKING:
    from ..geometry.camera import Camera
    from ..render import RenderResult
    from .progress import StageProgress

PROXY = "proxy"
RENDERER = "renderer"


@dataclass(frozen=True)
class Stage:
    """Declaration of one stage.

    needs: stage names, PROXY or RENDERER. needs_for(params) -> the part of `needs` a
    run with these parameters reads (default: all of it); the rest is neither planned nor
    passed, so a setting that reads less computes less. summary: one line for `ibr methods`
    and `ibr params`. fingerprint(source, params, method) -> JSON value: what outside the cache
    decides the output (ingest: the photos' hashes; video/evaluate: the renderer's version).
    exports: (file in the artifact, path under <workdir>/out/) copied after each run.
    isolated: run in a child process (pipeline.core.isolate), for stages whose native code
    can abort the process. space(inputs, params, source) -> bytes: about how much disk the
    stage writes, checked before it starts (default: 4 MB and a quarter of its inputs).
    """

    name: str
    version: str
    params: type
    needs: tuple[str, ...]
    run: Callable[["StageContext"], dict | None]
    summary: str
    fingerprint: Callable[[Path | None, object, "Method | None"], object] | None = None
    exports: tuple[tuple[str, str], ...] = ()
    isolated: bool = False
    space: Callable[[dict[str, Artifact], object, Path | None], int] | None = None
    needs_for: Callable[[object], tuple[str, ...]] | None = None

    def params_of(self, artifact: Artifact):
        """The parameter dataclass an artifact of this stage was computed with."""
        return build_params(self.name, self.params, artifact.meta.get("params", {}))


class Renderer(Protocol):
    """What a method's `load` returns: renders (H, W) images of any camera."""

    def render(self, camera: "Camera") -> "RenderResult": ...


@dataclass(frozen=True)
class Method:
    """Declaration of one image-based-rendering method.

    name: the `--method` name. proxy: the stage that fits the proxy. load(artifacts) ->
    Renderer, from the artifacts of the proxy stage and of `render_inputs`, by stage name.
    renderer_version: bump when the renderer's images change; it is in the keys of the
    stages that render (video, evaluate), which then re-render without re-fitting.
    help: one line for `ibr methods`. wants_gpu: batch jobs of this method ask a Dask
    cluster for a GPU worker. stages: further stages only this method uses (they are
    registered with it). preview(artifacts) -> Preview: the proxy as primitives the 3D
    viewer draws (`ibr view`); None: the viewer shows the cameras and points only.
    """

    name: str
    proxy: Stage
    load: Callable[[dict[str, Artifact]], Renderer]
    renderer_version: str
    render_inputs: tuple[str, ...]
    help: str
    wants_gpu: bool = False
    stages: tuple[Stage, ...] = ()
    preview: Callable[[dict[str, Artifact]], "Preview"] | None = None

    @property
    def renderer_stages(self) -> tuple[str, ...]:
        """The stages whose artifacts `load` reads: the proxy stage first."""
        return (self.proxy.name, *(s for s in self.render_inputs if s != self.proxy.name))

    def load_renderer(self, artifacts: dict[str, Artifact]) -> Renderer:
        return self.load({name: artifacts[name] for name in self.renderer_stages})


@dataclass
class Preview:
    """A proxy as primitives for the 3D viewer, in world coordinates (any may be empty).
    points (N, 3) with colors (N, 3) uint8; mesh: vertices (V, 3), faces (F, 3), vertex
    colors (V, 3) uint8; gaussians: centers (G, 3), covariances (G, 3, 3), rgbs (G, 3) in
    [0, 1], opacities (G, 1); images: [(image (H, W, 3) uint8, camera_to_world (4, 4) of
    the image plane (OpenCV axes: x right, y down), width, height in scene units)]."""

    points: tuple | None = None
    mesh: tuple | None = None
    gaussians: tuple | None = None
    images: list | None = None


def renderer_fingerprint(source, params, method: Method | None) -> dict:
    """Stage fingerprint for stages that render: the method's renderer version."""
    return {"renderer": method.proxy.name if method else None, "version": method.renderer_version if method else "0"}


@dataclass
class StageContext:
    """What `Stage.run` gets.

    params: the stage's parameter dataclass. inputs: artifacts of the needed stages, by
    stage name. out: the (temporary) folder to write into. source: the photo folder or
    video, for source stages. method: the run's method. fingerprint: what
    Stage.fingerprint returned (part of the key). scratch: a folder that survives an
    interrupted run of this key (checkpoints); deleted on publish. run(...) may return a
    dict of small metadata, stored as artifact.json's "data".
    """

    stage: str
    params: object
    inputs: dict[str, Artifact]
    out: Path
    progress: "StageProgress"
    source: Path | None = None
    method: Method | None = None
    fingerprint: object = None
    scratch: Path | None = None

    def renderer(self) -> Renderer:
        """The run's method's renderer, loaded from this stage's inputs."""
        if self.method is None:
            raise RuntimeError(f"stage {self.stage} renders, but the run has no method")
        return self.method.load_renderer(self.inputs)

    def warn(self, message: str) -> None:
        self.progress.warn(message)

    def info(self, message: str) -> None:
        self.progress.info(message)
