"""Machinery shared by every layer: atomic file writes, hashing, run provenance."""
