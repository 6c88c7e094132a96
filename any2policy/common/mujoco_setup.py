"""Import MuJoCo safely on CPU machines.

Two facts measured on our machines (docs/environment.md):
* offscreen rendering works with OSMesa; EGL failed on llvmpipe. Default to osmesa unless the user
  chose a backend (on a GPU machine `MUJOCO_GL=egl` is faster).
* dm_control renders through a helper thread by default; when a render context is garbage-collected
  later (e.g. inside an unrelated torch call) its `__del__` waits on that thread and the process
  deadlocks (seen in the test suite). Our renderers are single-threaded, so offloading is turned off.
* creating a torch optimiser imports `torch._dynamo` (and triton); if that happens after MuJoCo's
  OSMesa context is loaded, Python segfaults. So torch._dynamo is imported *first*, here.

Every module that imports mujoco, gymnasium's MuJoCo envs, dm_control or metaworld calls
:func:`setup_mujoco` before doing so.
"""

from __future__ import annotations

import os


def setup_mujoco() -> None:
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    if os.environ["MUJOCO_GL"] == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    os.environ.setdefault("LP_NUM_THREADS", "0")
    os.environ.setdefault("DISABLE_RENDER_THREAD_OFFLOADING", "1")
    import torch._dynamo  # noqa: F401  (must precede mujoco, see module docstring)


def fast_cpu_visuals(model) -> None:
    """Shadows and multisampling off: ~100x faster CPU renders (18 ms -> 0.2 ms per 128x128 frame).

    Call before creating a renderer. Reflections off too (dm_control scenes use them).
    """
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0
    if hasattr(model, "light_castshadow"):
        model.light_castshadow[:] = 0
    if hasattr(model, "mat_reflectance"):
        model.mat_reflectance[:] = 0
