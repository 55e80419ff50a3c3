"""Support for the tests, the benchmarks and the demo (not shipped with the packages).

A top-level package, beside ``robot``, ``station`` and ``shared`` and importing
from none of them at import time: ``tests/`` (pytest puts the repository on the
path), ``bench/`` and ``scripts/`` (which put it on the path themselves) all
import it, and neither ``robot`` nor ``station`` may import the other's helpers.
"""
