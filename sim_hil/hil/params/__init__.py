"""Per-vehicle HIL profiles and firmware parameter files (package data)."""
