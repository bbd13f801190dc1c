"""Helpers for tests and benchmarks that start real components, ours and users': the pytest plugin (``plugin.py``, its
``flatcloud_*`` fixtures), daemons in a thread (``daemon.py``), the built-in recording (``data/``), a local nats-server
(``nats.py``)."""
