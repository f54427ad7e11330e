"""Generated toy tasks of SPEC §4: ``pointer-chase`` (VLM) and ``tabletop`` (VLA)."""
