"""Offscreen rendering. MuJoCo picks its GL backend from MUJOCO_GL when it is first imported,
so ``ensure_gl_backend`` must run before that: with no display we choose EGL."""

from __future__ import annotations

import os


def ensure_gl_backend() -> None:
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"
    if os.environ.get("MUJOCO_GL") == "egl":
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


class CameraRenderer:
    """One mujoco.Renderer per image size, reused for every camera and frame."""

    def __init__(self, model, height: int, width: int):
        import mujoco

        # The offscreen buffer must hold the image; growing it on the shared model is harmless.
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        self.renderer = mujoco.Renderer(model, height=height, width=width)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def render(self, data, camera: str):
        self.renderer.update_scene(data, camera=camera)
        return self.renderer.render()

    def close(self) -> None:
        self.renderer.close()
