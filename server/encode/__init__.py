"""Stage 2, encoding: each tick's frames in both codecs, once per tick whatever the number of viewers."""
