"""Helpers shared by every component."""
