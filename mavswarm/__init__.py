"""mavswarm: formation flight of MAVLink UAV swarms with the wireless delay taken into account.

The analysis core (:mod:`mavswarm.control`, :mod:`mavswarm.stability`,
:mod:`mavswarm.reliability`) is pure numerics; :mod:`mavswarm.config` loads and
validates scenarios; :mod:`mavswarm.cli` is the ``mavswarm`` command.
"""

__version__ = "0.1.0"
