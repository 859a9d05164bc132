"""Reference joint-module protocol (placeholder until the codec lands)."""
PROTOCOL = None
