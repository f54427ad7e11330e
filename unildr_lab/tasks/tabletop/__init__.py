"""The ``tabletop`` VLA toy of SPEC §4: a kinematic tabletop, a scripted expert, observations."""
