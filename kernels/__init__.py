"""Device code only: OpenCL programs with their header in ``cl/``, GLSL programs in ``glsl/``.

This file exists so the folder is a package that ``importlib.resources`` can
read; nothing here is Python code to import.
"""
