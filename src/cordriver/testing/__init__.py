"""Test helpers that build small but complete inputs by code (no real data needed)."""
