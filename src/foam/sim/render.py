"""Offscreen rendering. MuJoCo picks its GL backend from MUJOCO_GL when it is first imported,
so ``ensure_gl_backend`` must run before that: with no display we choose EGL."""

from __future__ import annotations

import os


def ensure_gl_backend() -> None:
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"
    if os.environ.get("MUJOCO_GL") == "egl":
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


_LLVM_ORDER_SETTLED = False


def _load_triton_before_mesa() -> None:
    """Import triton (if installed) before the first GL context exists.

    Mesa's llvmpipe and triton each bring their own LLVM; importing triton after llvmpipe has
    loaded segfaults the process (seen here: render a frame, then torch's optimizer imports
    torch._dynamo → triton). The other order is safe and costs ~0.25 s once per process.
    """
    global _LLVM_ORDER_SETTLED
    if _LLVM_ORDER_SETTLED:
        return
    _LLVM_ORDER_SETTLED = True
    import importlib.util

    if importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


class CameraRenderer:
    """One mujoco.Renderer per image size, reused for every camera and frame."""

    def __init__(self, model, height: int, width: int):
        import mujoco

        _load_triton_before_mesa()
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
