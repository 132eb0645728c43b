"""Measurements of the CloudMatrix core (speed, accuracy, stability) and the slow references they
compare against (``brute_force``, ``refs``). Not part of the add-on: nothing here ships in the zip.

Run the scripts from the repository root, e.g. ``.venv/bin/python -m benchmarks.evaluate``.
"""
