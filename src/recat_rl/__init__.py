"""recat_rl: ReCAT's structured recurrent memory as TorchRL components.

Layers (imports point downwards only): ``ops`` (kernels) -> ``nn`` (blocks) -> ``modules``
(TensorDict modules) -> ``envs`` / ``data`` -> ``training`` / ``evaluation`` -> ``cli``.
See ``DESIGN.md`` in the shared folder and ``CONTRIBUTING.md``.
"""

__version__ = "0.1.0"
