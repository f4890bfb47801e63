"""Thin processes around the pure nodes of :mod:`afm_core`: settings -> session -> node -> loop."""
