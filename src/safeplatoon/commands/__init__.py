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
- :mod:`.common`: the one config resolution of the commands (with the cross-section driver checks)
  and the size limits; :mod:`.exits`: the exit codes and :class:`~.exits.CommandError`

Output folders: every command but ``train`` checks ``--out`` (the raw string) with
:func:`safeplatoon.runtime.io.check_staged_output` before any work and writes through
:func:`safeplatoon.runtime.io.staged_output`; ``train`` uses :func:`safeplatoon.marl.mappo.prepare_run_dir`.
"""
