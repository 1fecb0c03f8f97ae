"""The `exo` command line and the supervisor: the one layer that knows every part of the system."""
