"""Device code only: OpenCL ``.cl`` programs with their ``.h`` header, and GLSL ``.glsl`` programs.

This file exists so the folder is a package that ``importlib.resources`` can
read; nothing here is Python code to import.
"""
