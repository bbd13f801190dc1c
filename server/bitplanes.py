"""Bit-plane packing, shared with the viewers: see :mod:`flatcloud.proto.bitplanes`."""

from flatcloud.proto.bitplanes import last_word_mask, pack, unpack, words_per_row  # noqa: F401
