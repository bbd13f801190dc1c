"""The weather server, one package per stage: ``sim`` (scenes, the automaton on OpenCL, its NumPy twin, the smoothing
and the atlas), ``encode`` (each tick's frames in both codecs), ``serve`` (the serving core, the service and its
operations) and ``fanout`` (NATS publishing and relays).  docs/architecture.md draws them."""
