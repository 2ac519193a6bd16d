"""A third-person view of the workcell (arm, panel, buck) for videos people watch.

The policy's own cameras (the wrist view of the opening and the close-up of a jamb, rendered by
the JAX ray caster in `render.py`) are what it learns from, not what a person wants to see. This
view is MuJoCo's own OpenGL renderer (`mujoco.Renderer`) on a MuJoCo C copy of one world,
headless: EGL where an NVIDIA GPU is visible, OSMesa (software, any CPU) elsewhere, as MuJoCo
Playground does. OSMesa is a system library (Debian/Ubuntu: ``apt-get install libosmesa6``).

MuJoCo picks its GL backend from ``MUJOCO_GL`` when it is imported. `choose_gl` sets the
variable only where the user has not, and re-reads it if mujoco was imported first (``import
iil_jax`` imports it). Anything that stops a GL context or renderer from being created raises
`ViewerUnavailable`, so callers can fall back to the policy cameras.
"""

from __future__ import annotations

import dataclasses
import glob
import importlib
import os
import sys

import numpy as np

GL_HELP = (
    "MuJoCo's renderer needs EGL (NVIDIA GPU) or OSMesa (CPU: apt-get install libosmesa6); "
    "MUJOCO_GL=egl|osmesa picks one"
)


class ViewerUnavailable(RuntimeError):
    """No GL context or renderer could be created (no EGL/OSMesa library, no display, ...)."""


@dataclasses.dataclass(frozen=True)
class ViewCamera:
    """A free camera (`mujoco.MjvCamera`): it looks at `lookat` (world, m) from `distance` m,
    turned `azimuth` deg about the vertical (0: looking along +x) and `elevation` deg above
    the horizon (negative: from above)."""

    lookat: tuple[float, float, float] = (0.55, 0.0, 0.5)
    distance: float = 1.9
    azimuth: float = 60.0
    elevation: float = -30.0


# From the arm's side and front, 60 deg off the insertion axis (+x, into the buck) and 30 deg
# from above, looking at a point between the arm's shoulder and the opening (the buck's front
# face is at x = 0.8 m, the opening's centre 0.6 m up): the whole arm, the panel's travel into
# the opening and the buck's front face fill a 4:3 frame, and the gap between the panel's edge
# and the near jamb shows how far in it is.
DEFAULT_CAMERA = ViewCamera()


def nvidia_visible() -> bool:
    """Whether this machine shows an NVIDIA GPU (its device files), without initialising CUDA."""
    return bool(glob.glob("/dev/nvidia[0-9]*"))


def choose_gl() -> str:
    """Sets ``MUJOCO_GL`` unless the user has (egl with an NVIDIA GPU, else osmesa) and makes
    an already imported mujoco use it; returns the backend in effect."""
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    backend = "egl" if nvidia_visible() else "osmesa"
    os.environ["MUJOCO_GL"] = backend
    gl_context = sys.modules.get("mujoco.rendering.classic.gl_context")
    if gl_context is not None and getattr(gl_context, "_MUJOCO_GL", backend) != backend:
        # mujoco read the (unset) variable when it was imported: read it again. The renderer
        # looks its context class up in this module when it is created.
        importlib.reload(gl_context)
    return backend


def new_renderer(model, height: int, width: int):
    """`mujoco.Renderer(model, height, width)`: the one place a GL context is created."""
    import mujoco

    return mujoco.Renderer(model, height, width)


class ThirdPersonViewer:
    """``viewer(qpos (nq,)) -> uint8 [height, width, 3]``: one world seen by `camera`.

    Owns a GL context: `close()` it (or use ``with``) when done."""

    def __init__(self, mj_model, height: int, width: int, camera: ViewCamera = DEFAULT_CAMERA):
        import mujoco

        model = mj_model.__copy__()  # its own offscreen buffer size; the env's model is untouched
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        try:
            choose_gl()  # loads the GL library where mujoco was imported first
            self._renderer = new_renderer(model, height, width)
        except Exception as e:  # ImportError, GL errors, a missing display or library
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ViewerUnavailable(
                f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}: {first}. {GL_HELP}"
            ) from e
        self._model = model
        self._data = mujoco.MjData(model)
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._camera.lookat[:] = camera.lookat
        self._camera.distance = camera.distance
        self._camera.azimuth = camera.azimuth
        self._camera.elevation = camera.elevation
        self._option = mujoco.MjvOption()
        self._option.sitegroup[:] = 0  # no site markers (the seat target's dot)
        self.shape = (height, width, 3)

    def __call__(self, qpos: np.ndarray) -> np.ndarray:
        """The view of the world at `qpos` (the world's MuJoCo C copy, as
        `window_insertion.make_mj_data` makes it; rendering needs only the positions)."""
        import mujoco

        self._data.qpos[:] = np.asarray(qpos, np.float64)
        mujoco.mj_kinematics(self._model, self._data)
        mujoco.mj_camlight(self._model, self._data)  # the lights' poses (mj_forward's part)
        self._renderer.update_scene(self._data, self._camera, self._option)
        return self._renderer.render()

    def close(self) -> None:
        if getattr(self, "_renderer", None) is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> ThirdPersonViewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
