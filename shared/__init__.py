"""exo-hlc common library: message contract, key space, config, Zenoh session factory, gait data layer.

Everything here is used by two or more parts of the system; services and the CAN bridge depend on
this package and never on each other.
"""

__version__ = "0.1.0"
