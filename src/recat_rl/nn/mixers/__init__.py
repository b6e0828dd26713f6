"""Memory mixers (update rules) on plain tensors, and the stack of them.

Each rule is one file (:mod:`.mamba2`, :mod:`.mamba3`, :mod:`.gated_deltanet`,
:mod:`.gated_deltanet2`, :mod:`.attention`) implementing :class:`.base.Mixer`; :mod:`.conv`
and :mod:`.norm` are their shared parts, :mod:`.stack` the memory stack, :mod:`.selfcheck` the
``recat-rl rules`` check. Build one by name with :func:`recat_rl.nn.build_mixer`."""
