"""Test-wide settings: single-threaded BLAS (idle BLAS threads steal the second core from numba)."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "2")


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def small_scene(tmp_path_factory):
    """A small building and a tank, generated here and loaded through the mesh-file path of
    ``get_scene`` with the CB profile of Table II (for end-to-end missions)."""
    import trimesh

    from fleetscan.sims.scenes import get_scene

    main = trimesh.creation.box(extents=(4.0, 3.0, 2.5))
    main.apply_translation((0.0, 0.0, 1.25))
    tank = trimesh.creation.cylinder(radius=0.6, height=2.0, sections=16)
    tank.apply_translation((3.2, 0.5, 1.0))
    path = tmp_path_factory.mktemp("scene") / "small.ply"
    trimesh.util.concatenate([main, tank]).export(path)
    return get_scene(str(path), profile_from="cb")
