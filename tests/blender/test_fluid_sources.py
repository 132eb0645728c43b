"""Fluid domains as sources (issue 9, item 1), made with Blender's own Quick Smoke / Quick Fire and
a short low-resolution bake. Each case runs in a subprocess (``fluid_worker.py``: the test-only
Mantaflow workaround, and the abort at exit a fluid domain causes in the bpy module)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mantaflow_workaround  # noqa: E402

WORKER = Path(__file__).resolve().parent / "fluid_worker.py"

pytestmark = pytest.mark.skipif(
    not mantaflow_workaround.available(), reason="Mantaflow workaround needs nm and the bpy library"
)


def run_case(case: str, ext_zip: Path, out: Path) -> dict:
    r = subprocess.run(
        [sys.executable, str(WORKER), case, str(ext_zip), str(out)],
        capture_output=True, text=True, timeout=600,
    )
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("FLUID_RESULT ")]
    assert r.returncode == 0 and lines, f"worker {case} failed (rc {r.returncode}):\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}"
    return json.loads(lines[-1][len("FLUID_RESULT "):])


@pytest.fixture(scope="module")
def smoke(ext_zip, tmp_path_factory) -> dict:
    return run_case("quick_smoke", ext_zip, tmp_path_factory.mktemp("smoke"))


def test_quick_smoke_domain_converts_its_cache(smoke):
    """Catches: a smoke domain converted as a mesh (a static box of metaballs filling the domain,
    issue 9) instead of its baked smoke."""
    assert smoke["kind"] == "FLUID" and smoke["grid"] == "density"
    f3 = smoke["frame3"]
    # the smoke sits around the emitter (x = 0.3), far inside the 2.8 x 2.8 x 4.8 domain box
    lo, hi = np.array(smoke["domain_lo"]), np.array(smoke["domain_hi"])
    assert np.all(np.array(f3["hi"]) - np.array(f3["lo"]) < 0.5 * (hi - lo))
    np.testing.assert_allclose(f3["centroid"], f3["domain"]["centroid"], atol=0.08)


def test_quick_smoke_follows_the_simulation_frame_by_frame(smoke):
    """Catches: the cloud frozen at the convert frame. Frames 3 and 6 differ, and each one's
    centre of mass matches that frame of the simulation as Blender holds it (the evaluated
    domain's density grid, not the cache files the add-on reads)."""
    f3, f6 = smoke["frame3"], smoke["frame6"]
    assert f6["domain"]["centroid"][2] - f3["domain"]["centroid"][2] > 0.01  # the smoke rose
    for f in (f3, f6):
        np.testing.assert_allclose(f["centroid"], f["domain"]["centroid"], atol=0.08)
    assert f6["centroid"][2] - f3["centroid"][2] > 0.5 * (
        f6["domain"]["centroid"][2] - f3["domain"]["centroid"][2])


def test_quick_smoke_animation_render_follows_the_cache(smoke):
    """Catches: an animation render (``blender -b -a``) drawing the convert frame's smoke on
    every frame. Each rendered frame's cloud is the one frame_set gives for that frame."""
    frames = smoke["render"]
    assert set(frames) == {"3", "4", "5", "6"}
    for f in ("3", "6"):
        np.testing.assert_allclose(frames[f]["centroid"], smoke[f"frame{f}"]["centroid"],
                                   atol=1e-4)
        assert frames[f]["mass"] == pytest.approx(smoke[f"frame{f}"]["mass"], rel=1e-4)


def test_quick_smoke_material_sets_the_optics(smoke):
    """Catches: the domain material ignored (issue 9: ~3x brighter and opaque white). Quick
    Smoke's Principled Volume (density 5, colour 0.5 grey, anisotropy 0) gives albedo 0.5, g 0,
    and extinction 5 x density per unit: the cloud's optical mass is the grid's integral x 5
    (the fill drops blocks under the density threshold: within 25 %)."""
    assert smoke["material_density"] == 5.0
    f3 = smoke["frame3"]
    assert f3["albedo"] == pytest.approx(0.5, abs=1e-6)
    assert f3["g_direct"] == pytest.approx(0.0, abs=1e-6)
    assert f3["mass"] == pytest.approx(5.0 * f3["domain"]["integral"], rel=0.25)
    assert "Principled Volume" in smoke["optics"]


def test_quick_smoke_density_5_is_five_times_density_1(smoke):
    """Catches: the material's density not reaching the cloud: 5 -> 1 divides the optical mass
    by 5 (the same metaballs)."""
    d5, d1 = smoke["frame6"], smoke["density1"]
    assert d1["count"] == d5["count"]
    assert d5["mass"] / d1["mass"] == pytest.approx(5.0, rel=0.02)


def test_quick_smoke_offers_the_grids_present(smoke):
    """Catches: a text field for the grid (issue 9: a cache without 'density' could not be
    converted). The cloud's Grid enum lists the cache's float grids."""
    assert smoke["grid_items"][0] == "density"
    assert {"flame", "temperature"} <= set(smoke["grid_items"])


def test_fire_domain_converts_the_flame_grid(ext_zip, tmp_path):
    """Catches: no way to pick a grid. Quick Fire's cache converted with grid='flame' reads the
    flame grid (a different cloud from the density grid's); the panel enum switches it back; the
    multiplier scales the optical mass."""
    r = run_case("fire_grids", ext_zip, tmp_path)
    assert r["operator_items"][0] == "AUTO"
    assert {"density", "flame", "temperature"} <= set(r["operator_items"])
    assert r["grid"] == "flame" and r["grid_after_enum"] == "density"
    assert r["flame"]["mass"] > 0 and r["density"]["mass"] > 0
    assert abs(r["flame"]["mass"] / r["density"]["mass"] - 1.0) > 0.05
    assert r["density_x2"]["mass"] / r["density"]["mass"] == pytest.approx(2.0, rel=0.05)


def test_unbaked_domain_says_how_to_bake(ext_zip, tmp_path):
    """Catches: an unbaked domain converted without a word into a box of metaballs (issue 9)."""
    r = run_case("unbaked", ext_zip, tmp_path)
    assert "Smoke Domain" in r["unbaked"] and "not baked" in r["unbaked"]
    assert "Physics > Fluid > Cache > Bake Data" in r["unbaked"]
    assert not r["cloud_made"]
    assert r["panel_unbaked"] == ["Cache not baked: Physics > Fluid > Cache > Bake Data (cache "
                                  "type Modular or All)"]
    assert r["panel_baked"] == ["Cache: 6 frames baked"]
    assert r["freed_files"] == 0  # Free Data deleted the cache files
    assert "not baked" in r["freed"] and "Bake Data" in r["freed"]
    assert "Format Volumes to OpenVDB" in r["uni"]
    assert "liquid domain" in r["liquid"]


def test_cache_reads_in_a_process_without_mantaflow(ext_zip, tmp_path):
    """Catches: a fluid cloud that needs a working Mantaflow (the evaluated domain's grids): a
    saved file reopened in a plain PyPI bpy process, where Mantaflow cannot load a frame, gives
    the same cloud from the cache files (relative cache path next to the .blend)."""
    baked = run_case("bake_and_save", ext_zip, tmp_path)["frame4"]
    plain = run_case("reopen_unpatched", ext_zip, tmp_path)["frame4"]
    assert plain["count"] == baked["count"] > 0
    np.testing.assert_allclose(plain["centroid"], baked["centroid"], atol=1e-5)
    assert plain["mass"] == pytest.approx(baked["mass"], rel=1e-5)
