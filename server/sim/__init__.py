"""Stage 1, simulation: scenes, the cloud automaton on OpenCL and its NumPy twin, the smoothing, the atlas."""
