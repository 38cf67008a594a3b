"""Headless rendering of rollouts with ``mujoco.Renderer`` and GIF/MP4 writing (imageio).

``MUJOCO_GL`` is read by mujoco at import time; if it is unset, ``render`` sets it to ``egl``
and switches mujoco's GL context class to EGL for this process (never at import of dexjax).
"""

from __future__ import annotations

import os
from typing import Any, Sequence

import numpy as np


def _ensure_gl() -> None:
    if os.environ.get("MUJOCO_GL"):
        return
    os.environ["MUJOCO_GL"] = "egl"
    try:
        from mujoco.egl import GLContext
        from mujoco.rendering.classic import gl_context

        gl_context.GLContext = GLContext
    except Exception:  # noqa: BLE001  -- reported by render() when the renderer fails
        pass


def _qpos_frames(datas_or_states: Any) -> np.ndarray:
    """``[T, nq]`` from an EnvState / mjx.Data with a leading time axis, a sequence of them,
    or the ``qpos`` array itself (``[T, nq]`` or ``[nq]``)."""
    if isinstance(datas_or_states, (list, tuple)):
        return np.stack([_qpos_frames(x).reshape(-1) for x in datas_or_states])
    if hasattr(datas_or_states, "qpos") or hasattr(datas_or_states, "obs"):
        q = np.asarray(getattr(datas_or_states, "data", datas_or_states).qpos)
    else:  # an array of joint positions
        q = np.asarray(datas_or_states)
    return q[None] if q.ndim == 1 else q


def render(env, datas_or_states: Any, height: int = 240, width: int = 320,
           camera: str | int = "fixed") -> np.ndarray:
    """Renders a rollout to frames.

    Args:
      env: a dexjax env (its ``mj_model`` is used).
      datas_or_states: ``EnvState`` or ``mjx.Data`` with a leading time axis ``[T, ...]``, a
        single one, a sequence of them, or joint positions ``[T, nq]``.
      height, width: frame size in pixels.
      camera: camera name or id (the scenes define ``"fixed"``); -1 for the free camera.
    Returns:
      ``uint8 [T, H, W, 3]`` frames.
    Raises:
      RuntimeError: when no OpenGL backend works (names what was tried).
    """
    import mujoco

    _ensure_gl()
    m = getattr(env, "mj_model", None) or env.unwrapped.mj_model
    qpos = _qpos_frames(datas_or_states)
    try:
        renderer = mujoco.Renderer(m, height=height, width=width)
    except Exception as e:  # noqa: BLE001
        raise RuntimeError(
            f"headless rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: {e}. "
            "Install an EGL driver (Mesa: libegl1 libgles2) and set MUJOCO_GL=egl, or "
            "MUJOCO_GL=osmesa with libosmesa6.") from e
    d = mujoco.MjData(m)
    frames = []
    try:
        for q in qpos:
            d.qpos[:] = q
            mujoco.mj_forward(m, d)
            renderer.update_scene(d, camera=camera)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return np.stack(frames).astype(np.uint8)


def write_video(frames: np.ndarray | Sequence[np.ndarray], path: str, fps: int = 50) -> str:
    """Writes ``uint8 [T, H, W, 3]`` frames to ``path`` (``.gif`` or ``.mp4``); returns path."""
    import imageio

    frames = [np.asarray(f, dtype=np.uint8) for f in frames]
    if str(path).lower().endswith(".gif"):
        imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps)
    return str(path)
