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


@pytest.fixture(scope="session")
def fleet_scene(tmp_path_factory):
    """A building with an annex and a tank, CB profile; ``(mesh path, Scene)`` for the process-fleet
    tests, whose agent processes load the scene from the path."""
    import trimesh

    from fleetscan.sims.scenes import get_scene

    main = trimesh.creation.box(extents=(6.0, 4.0, 3.0))
    main.apply_translation((0.0, 0.0, 1.5))
    annex = trimesh.creation.box(extents=(2.0, 2.0, 1.5))
    annex.apply_translation((4.0, 0.0, 0.75))
    tank = trimesh.creation.cylinder(radius=0.8, height=2.5, sections=20)
    tank.apply_translation((-4.5, 1.0, 1.25))
    path = tmp_path_factory.mktemp("fleet_scene") / "small.ply"
    trimesh.util.concatenate([main, annex, tank]).export(path)
    return str(path), get_scene(str(path), profile_from="cb")


@pytest.fixture(scope="session")
def box_mesh_path(tmp_path_factory):
    """A 4 x 3 x 2.5 m box standing on the ground, as a mesh file (benchmarks that take ``--scene PATH``)."""
    import trimesh

    box = trimesh.creation.box(extents=(4.0, 3.0, 2.5))
    box.apply_translation((0.0, 0.0, 1.25))
    path = tmp_path_factory.mktemp("box") / "box.ply"
    box.export(path)
    return str(path)
