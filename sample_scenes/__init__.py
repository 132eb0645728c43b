"""Sample scenes, each built from nothing by a script and saved as a .blend.

    .venv/bin/python -m sample_scenes.cumulus OUT_DIR [--quick]      # or any scene name below
    .venv/bin/python -m tools.render cumulus --out out/cumulus       # build + render

Each module has ``NAME``, ``TITLE`` and ``build(out_dir, quick=False) -> Path`` (the saved .blend).
"""

SCENES = ("cumulus", "sunset", "weak_light", "stratocumulus", "cumulonimbus", "animation", "smoke")
