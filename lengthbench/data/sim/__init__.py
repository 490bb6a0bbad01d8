"""The procedural scene generator (built-in data in the AV2 / AV1 formats): see ``generate``."""
