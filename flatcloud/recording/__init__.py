"""Recordings: the stream a viewer receives, as an MCAP file (format.py), written by ``flatcloud record`` (recorder.py)
and served again by ``flatcloud replay`` (flatcloud.server.replay)."""
