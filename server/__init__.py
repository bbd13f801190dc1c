"""The simulation server: scenes, the cloud automaton on OpenCL, its NumPy twin, smoothing and the atlas."""
