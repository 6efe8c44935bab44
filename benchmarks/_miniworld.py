"""Headless MiniWorld baseline: random-action steps/s on ``MiniWorld-OneRoom-v0``.

Rendering is offscreen through pyglet's headless (EGL) backend, which on a
machine without a GPU uses Mesa's llvmpipe software rasteriser.  See
``benchmarks/SETUP.md`` for the Debian and pip packages this needs.

Run:  python benchmarks/_miniworld.py [n_steps] [seed]
"""

from __future__ import annotations

import ctypes
import sys
import time

import pyglet

# Must be set before miniworld (or anything else importing pyglet.gl/window)
# is imported: it makes pyglet create an EGL pbuffer context, no X display.
pyglet.options["headless"] = True

import gymnasium as gym  # noqa: E402  (after the headless switch)
import miniworld  # noqa: E402  (registers the MiniWorld-* envs)

ENV_ID = "MiniWorld-OneRoom-v0"


def _make_env(seed: int):
    env = gym.make(ENV_ID)  # default obs: 60x80x3 uint8 RGB
    env.action_space.seed(seed)
    return env


def miniworld_steps_per_second(n_steps: int, seed: int = 0) -> float:
    """Make the env, reset it, time ``n_steps`` random steps; return steps/s.

    The env is reset (not counted as a step, but its time is included)
    whenever an episode terminates or is truncated.  Env creation and the
    first reset are excluded from the timing.
    """
    if n_steps <= 0:
        raise ValueError("n_steps must be positive")
    env = _make_env(seed)
    try:
        env.reset(seed=seed)
        sample = env.action_space.sample
        step = env.step
        reset = env.reset
        t0 = time.perf_counter()
        for _ in range(n_steps):
            _, _, terminated, truncated, _ = step(sample())
            if terminated or truncated:
                reset()
        elapsed = time.perf_counter() - t0
    finally:
        env.close()
    return n_steps / elapsed


def gl_info() -> dict[str, str]:
    """GL vendor/renderer/version of the current pyglet context (after an env exists)."""
    from pyglet import gl

    def _s(name):
        p = gl.glGetString(name)
        return ctypes.cast(p, ctypes.c_char_p).value.decode() if p else "?"

    return {
        "vendor": _s(gl.GL_VENDOR),
        "renderer": _s(gl.GL_RENDERER),
        "version": _s(gl.GL_VERSION),
    }


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 2000
    s = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    sps = miniworld_steps_per_second(n, seed=s)
    # The shared GL context outlives the env, so the renderer can be queried now.
    info = gl_info()
    print(f"GL: {info['renderer']} | {info['version']} | {info['vendor']}")
    print(f"pyglet {pyglet.version}, miniworld {getattr(miniworld, '__version__', '?')}")
    print(f"{ENV_ID}: {n} steps, seed {s}: {sps:.1f} steps/s")
