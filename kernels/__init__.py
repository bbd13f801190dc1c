"""Device code only: OpenCL ``.cl`` programs and their shared ``.h`` header (GLSL later).

This file exists so the folder is a package that ``importlib.resources`` can
read; nothing here is Python code to import.
"""
