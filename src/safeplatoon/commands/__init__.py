"""The commands layer: one module per ``safeplatoon`` command.

Each module turns the command's arguments into a validated :class:`~safeplatoon.config.Config`
(flag -> config field mapping, checks that need more than one field), refuses bad input before
any work with one :class:`~safeplatoon.config.ConfigError` line, then calls the library and
writes the command's files. :mod:`safeplatoon.cli` only wires click options to these functions.
Nothing below this package imports it (see the layer test in ``tests/test_architecture.py``).

- :mod:`.simulate`: ``safeplatoon simulate``
- :mod:`.train`: ``safeplatoon train``
- :mod:`.calibrate`: ``safeplatoon calibrate``
- :mod:`.regions`: ``safeplatoon regions``
- :mod:`.reproduce`: ``safeplatoon reproduce``
"""
