"""MuJoCo scenes of wheeled vehicles on procedural road maps (no learning code here)."""
