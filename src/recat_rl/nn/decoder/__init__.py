"""Blocks of the action decoder: the flow-matching Transformer (:mod:`.transformer`) and the
flow-matching maths it trains and samples with (:mod:`.flow_matching`)."""
