"""Stage 4b, replay: a recording served as a live origin would serve it (feeder.py the pure core, service.py the shell)."""
