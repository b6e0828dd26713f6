"""recat_rl: ReCAT's structured recurrent memory as TorchRL components.

Layers (imports point downwards only): ``ops`` (kernels) -> ``nn`` (blocks) -> ``modules``
(TensorDict modules) -> ``envs`` / ``data`` -> ``training`` / ``evaluation`` -> ``cli``.
See ``docs/design.md`` (the design contract) and ``CONTRIBUTING.md``.
"""

__version__ = "0.1.0"
