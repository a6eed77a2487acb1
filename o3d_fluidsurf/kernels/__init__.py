"""Compiled inner loops (numba), one module per stage, and the one switch to their numpy references (:mod:`.runtime`)."""
