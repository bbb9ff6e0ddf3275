"""Rendering: orientation of the default camera, projection of known points, mesh simplification."""

import numpy as np
import pytest

from eventsae.envs.metaworld import MetaWorldBatchEnv

SIZE = 96


@pytest.fixture(scope="module")
def env():
    e = MetaWorldBatchEnv("reach-v3", 1, image_size=SIZE)
    e.reset([0], [0])
    yield e
    e.close()


def _marker_centroid(env, point, radius=0.015):
    """(column, row) centroid of the pixels a bright marker at ``point`` changes, and their count."""
    base = env.observe().image[0].astype(int)
    img = env.render_markers(0, np.asarray(point)[None], radius=radius, rgba=(0, 1, 0, 1)).astype(int)
    rows, cols = np.nonzero(np.abs(img - base).sum(-1) > 60)
    return np.array([cols.mean() + 0.5, rows.mean() + 0.5]), len(rows)


@pytest.mark.parametrize("point", [(0.0, 0.7, 0.1), (0.15, 0.6, 0.05), (-0.2, 0.5, 0.0), (0.0, 0.75, 0.45)])
def test_marker_appears_at_projected_pixel(env, point):
    centroid, npix = _marker_centroid(env, point)
    assert npix >= 3
    np.testing.assert_allclose(centroid, env.project(np.asarray(point)), atol=1.0)


def test_image_is_upright(env):
    # a point high above the table lands in the top part of the image, the table surface below it
    high = env.project(np.array([0.0, 0.75, 0.45]))
    table = env.project(np.array([0.0, 0.6, 0.0]))
    assert high[1] < SIZE * 0.25 < SIZE * 0.5 < table[1]
    centroid, _ = _marker_centroid(env, (0.0, 0.75, 0.45))
    assert centroid[1] < SIZE * 0.25
    # the wooden table top fills the bottom rows; the top rows are background, wall and arm
    img = env.observe().image[0].astype(float)
    r, g, b = img[..., 0] + 1e-6, img[..., 1], img[..., 2]
    wood = (r > 60) & (g / r > 0.65) & (g / r < 0.92) & (b / r > 0.5) & (b / r < 0.8)
    assert wood[-SIZE // 4:].mean() > 0.9
    assert wood[: SIZE // 8].mean() < 0.1


def test_simplified_meshes_render_like_full_meshes(env):
    with MetaWorldBatchEnv("reach-v3", 1, image_size=SIZE, mesh_max_faces=None) as full:
        ref = full.reset([0], [0]).image[0].astype(int)
    img = env.observe().image[0].astype(int)
    differs = np.abs(img - ref).max(-1) > 40
    assert differs.mean() < 0.02, f"{differs.mean():.3%} of the pixels differ"


def test_interpreter_exit_after_rendering_prints_no_gl_errors():
    """Contexts are freed before the GL display goes away at exit (mujoco.egl is imported lazily)."""
    import subprocess
    import sys

    code = ("from eventsae.envs import make_env\n"
            "env = make_env('reach-v3', 2)\n"
            "print(env.reset([0, 1], [0, 1]).image.shape)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "(2, 64, 64, 3)" in out.stdout
    assert "Error" not in out.stderr and "Traceback" not in out.stderr, out.stderr
