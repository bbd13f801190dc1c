"""References the viewer is checked against: the renderer's NumPy twin, ground truth and the path tracer."""
