"""Gated retrieval memory: a FIFO store of past features (:mod:`.memory`), read by gated
cross-attention (:mod:`.attention`)."""
