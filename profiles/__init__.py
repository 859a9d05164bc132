"""Shipped robot/session profiles (package data, found by name)."""
